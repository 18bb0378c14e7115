"""Playground's T1 and G1 humanoids offline: robot files from the packaged menagerie, the asymmetric path on CPU.

JAX compiles a T1 reset and step in a few minutes on a CPU core: one T1 env serves every slow test here, and the
other tasks are loaded and stepped with MuJoCo's C simulator on the model Playground built (no compilation).
"""

import time

import mujoco
import numpy as np
import pytest
import torch as th

pytest.importorskip("mujoco_playground")
jax = pytest.importorskip("jax")

from sb3_fasttd3 import FastTD3  # noqa: E402
from sb3_fasttd3.envs import playground  # noqa: E402
from sb3_fasttd3.envs.playground import ASSETS_PACKAGE, find_menagerie, make_playground_env  # noqa: E402

PACKAGED = playground.packaged_menagerie()
needs_packaged = pytest.mark.skipif(
    PACKAGED is None or not (PACKAGED / "booster_t1").is_dir(), reason=f"{ASSETS_PACKAGE} is not installed"
)
N_ENVS, EPISODE_LENGTH = 2, 4


@pytest.fixture
def no_download(monkeypatch):
    """Playground's clone of the menagerie must never run; the user's folders are not looked at."""
    from mujoco_playground._src import mjx_env

    def download():
        # Playground's own check: it clones when its folder is missing
        if not mjx_env.MENAGERIE_PATH.exists():
            raise AssertionError("Playground would download the menagerie")

    monkeypatch.setattr(mjx_env, "ensure_menagerie_exists", download)
    monkeypatch.delenv(playground.MENAGERIE_ENV_VAR, raising=False)


def test_missing_robot_fails_fast_naming_the_package(tmp_path, monkeypatch, no_download):
    started = time.perf_counter()
    # A folder the user names is the only one looked at, even with the packaged one installed
    with pytest.raises(FileNotFoundError, match=f"mujoco_menagerie/booster_t1.*pip install {ASSETS_PACKAGE}"):
        make_playground_env("T1JoystickFlatTerrain", n_envs=1, menagerie_path=tmp_path)
    monkeypatch.setenv(playground.MENAGERIE_ENV_VAR, str(tmp_path))
    with pytest.raises(FileNotFoundError, match=f"{tmp_path}.*MUJOCO_MENAGERIE_PATH.*{ASSETS_PACKAGE}"):
        make_playground_env("G1JoystickRoughTerrain", n_envs=1)
    monkeypatch.delenv(playground.MENAGERIE_ENV_VAR)
    # Neither Playground's own folder nor a packaged one
    from mujoco_playground._src import mjx_env

    monkeypatch.setattr(mjx_env, "MENAGERIE_PATH", tmp_path / "absent")
    monkeypatch.setattr(playground, "packaged_menagerie", lambda: None)
    with pytest.raises(FileNotFoundError, match=f"unitree_g1, found in none of: {tmp_path / 'absent'}"):
        make_playground_env("G1JoystickFlatTerrain", n_envs=1)
    assert time.perf_counter() - started < 10


def test_menagerie_order(tmp_path, monkeypatch, no_download):
    from mujoco_playground._src import mjx_env

    own = tmp_path / "own"
    (own / "booster_t1").mkdir(parents=True)
    monkeypatch.setattr(mjx_env, "MENAGERIE_PATH", own)
    monkeypatch.setattr(playground, "packaged_menagerie", lambda: tmp_path / "packaged")
    (tmp_path / "packaged" / "unitree_g1").mkdir(parents=True)
    # Playground's own folder when it has the robot, else the packaged one
    assert find_menagerie("T1JoystickRoughTerrain") == (own, "Playground's own mujoco_menagerie")
    assert find_menagerie("G1JoystickFlatTerrain") == (tmp_path / "packaged", f"the {ASSETS_PACKAGE} wheel")
    assert find_menagerie("G1JoystickFlatTerrain", own.parent / "packaged")[1] == "menagerie_path"
    # dm_control-suite tasks need no robot files; Go1 is not in the packaged folder
    assert find_menagerie("CheetahRun") is None
    with pytest.raises(FileNotFoundError, match="unitree_go1"):
        find_menagerie("Go1JoystickFlatTerrain")


@needs_packaged
@pytest.mark.slow
@pytest.mark.parametrize(
    "task, n_actions, n_state, n_privileged",
    [
        ("T1JoystickRoughTerrain", 23, 85, 180),
        ("G1JoystickFlatTerrain", 29, 103, 216),
        ("G1JoystickRoughTerrain", 29, 103, 216),
    ],
)
def test_humanoids_load_offline_and_step(task, n_actions, n_state, n_privileged, capsys, no_download):
    env = make_playground_env(task, n_envs=3, verbose=1)
    assert f"robot files from {PACKAGED} (the {ASSETS_PACKAGE} wheel)" in capsys.readouterr().out
    assert env.observation_space["state"].shape == (n_state,)
    assert env.observation_space["privileged_state"].shape == (n_privileged,)
    assert env.action_space.shape == (n_actions,) and env.num_envs == 3
    assert env.config.impl == "jax" and not env.config.push_config.enable
    # The model Playground built from the packaged files, stepped by MuJoCo (a JAX step compiles for minutes)
    model = env.env.mj_model
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    height = data.qpos[2]
    data.ctrl[:] = data.qpos[7 : 7 + model.nu]
    for _ in range(50):
        mujoco.mj_step(model, data)
    assert np.isfinite(data.qpos).all() and data.ncon > 0
    assert abs(data.qpos[2] - height) < 0.1


@pytest.fixture(scope="module")
def t1():
    if PACKAGED is None:
        pytest.skip(f"{ASSETS_PACKAGE} is not installed")
    # One env for the module: each instance compiles its own reset and step
    return make_playground_env("T1JoystickFlatTerrain", n_envs=N_ENVS, seed=0, episode_length=EPISODE_LENGTH)


@pytest.mark.slow
def test_t1_final_observations_are_the_pre_reset_states(t1):
    obs = t1.reset_tensors()
    assert obs["state"].shape == (N_ENVS, 85) and obs["privileged_state"].shape == (N_ENVS, 180)
    rng = np.random.default_rng(0)
    for t in range(1, EPISODE_LENGTH + 2):
        state_before, steps_before = t1._state, t1._steps
        actions = th.as_tensor(rng.uniform(-1, 1, size=(N_ENVS, 23)), dtype=th.float32)
        step = t1.step_tensors(actions)
        # The same compiled step from the state before, far from the time limit: no reset, the env's own next state
        # (arguments placed as step_tensors places them, so that this call does not compile again)
        jax_actions = jax.device_put(jax.numpy.asarray(actions.numpy()), t1._jax_device)
        _, _, expected, rewards, terminated, *_ = t1._step_fn(
            state_before, jax.numpy.zeros_like(steps_before), jax_actions, jax.random.PRNGKey(1)
        )
        for key in ("state", "privileged_state"):
            np.testing.assert_allclose(step.final_observations[key].numpy(), np.asarray(expected[key]), atol=1e-5)
        np.testing.assert_allclose(step.rewards.numpy(), np.asarray(rewards), atol=1e-5)
        assert step.terminations.tolist() == np.asarray(terminated).tolist()
        truncated = t == EPISODE_LENGTH
        assert step.truncations.all() == truncated and not step.terminations.any()
        if truncated:
            # A fresh start: the last action and the joint velocities are gone
            assert (step.observations["state"] - step.final_observations["state"]).abs().max() > 1e-2
            assert step.observations["state"][:, 58:81].abs().max() == 0
            assert step.episode_lengths.tolist() == [EPISODE_LENGTH] * N_ENVS
        else:
            assert all(th.equal(step.observations[key], step.final_observations[key]) for key in obs)


@pytest.mark.slow
def test_t1_asymmetric_learn_save_load(t1, tmp_path):
    model = FastTD3(
        "MultiInputPolicy",
        t1,
        batch_size=16,
        learning_starts=4,
        gamma=0.97,
        v_min=-10.0,
        v_max=10.0,
        policy_kwargs=dict(net_arch=[32, 32]),
        seed=0,
    )
    assert model.policy.actor_keys == ["state"] and model.policy.critic_only_keys == ["privileged_state"]
    model.learn(N_ENVS * 6)
    assert model._env_stepper.uses_tensor_step and model._n_updates == 2 * (6 - 2)
    model.save(tmp_path / "t1.zip")
    loaded = FastTD3.load(tmp_path / "t1.zip", env=t1)
    obs = {key: value.numpy() for key, value in t1.reset_tensors().items()}
    # The actor sees the 85 state values only: a different privileged_state gives the same action
    actions, _ = loaded.predict(obs, deterministic=True)
    other = dict(obs, privileged_state=obs["privileged_state"] + 1.0)
    np.testing.assert_allclose(loaded.predict(other, deterministic=True)[0], actions)
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], actions, atol=1e-6)
    assert actions.shape == (N_ENVS, 23)
