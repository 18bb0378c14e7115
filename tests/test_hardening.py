"""Hardening: exact resume, safe checkpoints, interruption, numerical faults, and the refused inputs."""

import json
import os
import pickle
import signal
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.common import checkpoints, env_state
from sb3_fasttd3.common.checkpoints import CheckpointError
from sb3_fasttd3.common.health import TrainingDivergedError
from sb3_fasttd3.envs import BatchedPendulumEnv
from tests.envs import UnboundedActionEnv, pendulum
from tests.helpers import SMALL, assert_same_state, small_model

REPOSITORY = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------------------------------- exact resume


def resume_run(mode: str, case: str, folder: Path) -> str:
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPOSITORY)}
    script = [sys.executable, str(REPOSITORY / "tests" / "resume_check.py"), mode, case, str(folder)]
    result = subprocess.run(script, cwd=folder, env=environment, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout.split()


@pytest.mark.parametrize(
    "case",
    [
        "fasttd3-pendulum-fp32",
        "fasttd3-tensor-bf16",
        "fastsac-pendulum-fp32",
        "fasttd3-pendulum-fitted-support",
        pytest.param("fasttd3-halfcheetah-fp32", marks=pytest.mark.slow),
    ],
)
def test_a_run_saved_and_resumed_in_a_fresh_process_is_the_uninterrupted_run(tmp_path, case):
    # 320 transitions in one process, against: saved at 160 by a callback (the run then stops, as a
    # crash would), loaded with its replay buffer in a new process, trained on to 320
    uninterrupted = resume_run("uninterrupted", case, tmp_path)
    first = resume_run("first", case, tmp_path)
    resumed = resume_run("resume", case, tmp_path)
    assert first[0] == "160" and resumed[0] == uninterrupted[0] == "320"
    assert resumed == uninterrupted  # transitions, updates, and the digest of the weights and optimiser states


def test_a_resume_without_the_envs_state_resets_them_and_says_so(tmp_path):
    model = small_model(make_vec_env("Pendulum-v1", n_envs=2), FastTD3, learning_starts=20)
    model.learn(60)
    model.save(tmp_path / "model.zip")
    other_env = DummyVecEnv([lambda: gym.wrappers.TimeLimit(gym.make("Pendulum-v1").unwrapped, 200)] * 2)  # other wrappers
    with pytest.warns(UserWarning, match="The envs' state could not be restored.*reset at the next learn"):
        loaded = FastTD3.load(tmp_path / "model.zip", env=other_env, force_reset=False)
    assert loaded._last_obs is None
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.num_timesteps == 80


def test_the_envs_state_is_saved_compressed_and_old_uncompressed_snapshots_still_restore(tmp_path):
    env = make_vec_env("HalfCheetah-v5", n_envs=4, seed=0)
    model = small_model(env, FastTD3, learning_starts=20)
    model.learn(80)
    model.save(tmp_path / "model.zip")
    # About 40 kB an env (a raw MjData is about 0.7 MB, and SB3 wrote the dict a second time as text: 11 MB here)
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        assert archive.getinfo("data").file_size < 1_000_000
    loaded = FastTD3.load(tmp_path / "model.zip", env=make_vec_env("HalfCheetah-v5", n_envs=4, seed=1), force_reset=False)
    assert np.array_equal(loaded.env.envs[0].unwrapped.data.qpos, env.envs[0].unwrapped.data.qpos)
    # A snapshot in the earlier versions' form (the dict itself) restores as before
    other = make_vec_env("HalfCheetah-v5", n_envs=4, seed=2)
    assert env_state.restore_vec_env(other, pickle.loads(zlib.decompress(env_state.snapshot_vec_env(env)))) is None
    for restored, original in zip(other.envs, env.envs):
        assert np.array_equal(restored.unwrapped.data.qvel, original.unwrapped.data.qvel)
        assert restored.get_wrapper_attr("_elapsed_steps") == original.get_wrapper_attr("_elapsed_steps")


# ---------------------------------------------------------------------------------------- safe checkpoints


@pytest.mark.parametrize("fault", ["rename", "write"])
def test_a_crash_during_a_save_leaves_the_previous_file_intact(tmp_path, monkeypatch, fault):
    model = small_model(algorithm=FastTD3, learning_starts=20)
    model.learn(40)
    model.save(tmp_path / "model")  # SB3 adds the .zip suffix
    model.save_replay_buffer(tmp_path / "buffer")
    before = {name: (tmp_path / name).read_bytes() for name in ("model.zip", "buffer.pkl")}
    model.learn(40, reset_num_timesteps=False)

    def crash(*args, **kwargs):
        raise KeyboardInterrupt

    if fault == "rename":  # the crash comes after the file is written, before it replaces the previous one
        monkeypatch.setattr(checkpoints.os, "replace", crash)
    else:  # the crash comes in the middle of writing: after the zip's first entry, after a part of the pickle
        real_writestr = zipfile.ZipFile.writestr

        def writestr_then_crash(self, *args, **kwargs):
            real_writestr(self, *args, **kwargs)
            crash()

        def dump_part_then_crash(obj, file, *args, **kwargs):
            file.write(b"\x80\x05partial")
            crash()

        monkeypatch.setattr(zipfile.ZipFile, "writestr", writestr_then_crash)
        monkeypatch.setattr(pickle, "dump", dump_part_then_crash)

    for save, name in ((model.save, "model"), (model.save_replay_buffer, "buffer")):
        with pytest.raises(KeyboardInterrupt):
            save(tmp_path / name)
    monkeypatch.undo()
    assert {name: (tmp_path / name).read_bytes() for name in before} == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["buffer.pkl", "model.zip"]  # no temporary left
    loaded = FastTD3.load(tmp_path / "model.zip")
    assert loaded.num_timesteps == 40


def test_damaged_or_foreign_files_are_refused_saying_what_they_are(tmp_path):
    model = small_model(algorithm=FastTD3, learning_starts=20)
    model.learn(40)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    content = (tmp_path / "model.zip").read_bytes()
    (tmp_path / "truncated.zip").write_bytes(content[: len(content) // 2])
    (tmp_path / "junk.zip").write_bytes(b"not a checkpoint at all")
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as archive:
        archive.writestr("something", "else")
    TD3("MlpPolicy", "Pendulum-v1", buffer_size=100).save(tmp_path / "td3.zip")
    small_model(algorithm=FastSAC, learning_starts=20).save(tmp_path / "fastsac.zip")
    cases = [
        ("truncated.zip", "truncated or damaged checkpoint"),
        ("junk.zip", "is not a checkpoint: not a zip file"),
        ("other.zip", "is a zip file but not a checkpoint saved by model.save"),
        ("td3.zip", "is not a FastTD3 checkpoint"),
        ("fastsac.zip", "is a FastSAC checkpoint: load it with FastSAC.load"),
    ]
    for name, message in cases:
        with pytest.raises(CheckpointError, match=message):
            FastTD3.load(tmp_path / name)
    with pytest.raises(FileNotFoundError):
        FastTD3.load(tmp_path / "missing.zip")
    # Another version's format
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        files = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(files["data"])
    data["_fasttd3_checkpoint_format"], data["_fasttd3_version"] = 2, "0.1.0"
    with zipfile.ZipFile(tmp_path / "old.zip", "w") as archive:
        for name, value in files.items():
            archive.writestr(name, json.dumps(data) if name == "data" else value)
    with pytest.raises(
        CheckpointError, match=r"saved by sb3-fasttd3 0\.1\.0 \(checkpoint format 2\).*Load it with sb3-fasttd3==0\.1\.0"
    ):
        FastTD3.load(tmp_path / "old.zip")
    # Other spaces than the env's
    with pytest.raises(CheckpointError, match="was trained with the observation space Box"):
        FastTD3.load(tmp_path / "model.zip", env=make_vec_env("MountainCarContinuous-v0"))
    action_env = DummyVecEnv([lambda: gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -1.0, 1.0)])
    with pytest.raises(CheckpointError, match="was trained with the action space Box"):
        FastTD3.load(tmp_path / "model.zip", env=action_env)
    # Replay buffers
    content = (tmp_path / "buffer.pkl").read_bytes()
    (tmp_path / "truncated.pkl").write_bytes(content[: len(content) // 2])
    (tmp_path / "junk.pkl").write_bytes(b"junk")
    for name in ("truncated.pkl", "junk.pkl"):
        with pytest.raises(CheckpointError, match="is not a replay buffer saved by save_replay_buffer"):
            model.load_replay_buffer(tmp_path / name)


# ---------------------------------------------------------------------------------------- interruption


class InterruptingEnv(gym.Wrapper):
    """Sends this process a Ctrl-C (SIGINT) from inside its ``step`` number ``at``."""

    def __init__(self, env: gym.Env, at: int):
        super().__init__(env)
        self.at, self.steps = at, 0

    def step(self, action):
        self.steps += 1
        if self.steps == self.at:
            signal.raise_signal(signal.SIGINT)
        return self.env.step(action)


@pytest.fixture
def python_sigint_handler():
    """Python's own SIGINT handler, which a process started in the background of a shell lacks (SIGINT ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_during_learn_leaves_a_consistent_model_that_saves_and_resumes(tmp_path, python_sigint_handler):
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0, wrapper_class=InterruptingEnv, wrapper_kwargs=dict(at=37))
    model = FastTD3("MlpPolicy", env, seed=0, learning_starts=20, **SMALL)
    with pytest.raises(KeyboardInterrupt):
        model.learn(1000)
    # The step that was interrupted completed: stored and counted
    assert model.num_timesteps == 2 * 37 and model.replay_buffer.size() == 2 * 37
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = FastTD3.load(tmp_path / "model.zip", env=make_vec_env("Pendulum-v1", n_envs=2, seed=0))
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == 2 * 37 + 40


def test_ctrl_c_during_a_gradient_step_waits_for_its_end(monkeypatch, python_sigint_handler):
    model = FastTD3("MlpPolicy", pendulum(), seed=0, learning_starts=0, **SMALL)
    model.learn(20)
    real_step = model.critic.optimizer.step
    calls = []

    def interrupted_step(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            signal.raise_signal(signal.SIGINT)  # between the critic loss and its Polyak update
        return real_step(*args, **kwargs)

    monkeypatch.setattr(model.critic.optimizer, "step", interrupted_step)
    target = [p.clone() for p in model.critic_target.parameters()]
    updates = model._n_updates
    with pytest.raises(KeyboardInterrupt):
        model.train(gradient_steps=4, batch_size=64)
    # One whole gradient step: the critic step, the actor step of that update, and the Polyak update
    assert model._n_updates == updates + 1 and len(calls) == 1
    assert any(not th.equal(a, b) for a, b in zip(target, model.critic_target.parameters()))


def test_checkpoint_callback_files_resume_training(tmp_path):
    model = small_model(algorithm=FastTD3, learning_starts=20)
    callback = CheckpointCallback(save_freq=20, save_path=str(tmp_path), name_prefix="run", save_replay_buffer=True)
    model.learn(80, callback=callback)
    latest = max(tmp_path.glob("run_*_steps.zip"), key=lambda path: int(path.stem.split("_")[1]))
    loaded = FastTD3.load(latest, env=pendulum())
    loaded.load_replay_buffer(tmp_path / f"run_replay_buffer_{latest.stem.split('_')[1]}_steps.pkl")
    assert loaded.replay_buffer.size() == loaded.num_timesteps == 80
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == 120


# ---------------------------------------------------------------------------------------- numerical faults


class PoisonWeights(BaseCallback):
    """Puts a NaN into the first weight of the first critic's layer ``layer`` at transition ``at``."""

    def __init__(self, at: int, layer: int):
        super().__init__()
        self.at = at
        self.layer = layer

    def _on_step(self) -> bool:
        if self.model.num_timesteps == self.at:
            with th.no_grad():
                self.model.critic.q_networks[0][self.layer].weight[0, 0] = float("nan")
        return True


def divergence_message(tmp_path, algorithm, layer: int) -> str:
    """:return: The message that stops training after a NaN is put into the first critic's layer ``layer`` (-1: the
    output layer), a checkpoint having been saved before."""
    model = small_model(algorithm=algorithm, learning_starts=20)
    model.learn(40)
    model.save(tmp_path / "before.zip")
    with pytest.raises(TrainingDivergedError) as caught:
        model.learn(200, callback=PoisonWeights(60, layer), reset_num_timesteps=False)
    return str(caught.value)


@pytest.mark.parametrize("algorithm", [FastTD3, FastSAC])
def test_a_non_finite_loss_stops_training_naming_it(tmp_path, algorithm):
    # In the output layer, whose NaN reaches the loss on every kernel (no ReLU after it)
    message = divergence_message(tmp_path, algorithm, layer=-1)
    assert "the critic loss became NaN or infinite at update" in message
    assert "non-finite parameters: critic.q_networks.0." in message  # the NaN loss's step spread it over the critic
    assert f"last checkpoint saved: {tmp_path / 'before.zip'}" in message


@pytest.mark.parametrize("algorithm", [FastTD3, FastSAC])
def test_a_non_finite_hidden_weight_stops_training_naming_it(tmp_path, algorithm):
    # A NaN before a ReLU: the layers pass it on to the loss, a fused oneDNN Linear+ReLU (bf16's default on CPU) turns
    # it into 0 and trains on, so the check of the parameters is what stops training there
    message = divergence_message(tmp_path, algorithm, layer=0)
    assert "non-finite parameters: critic.q_networks.0.0.weight" in message
    assert f"last checkpoint saved: {tmp_path / 'before.zip'}" in message


def test_with_strict_support_a_support_far_too_small_stops_training_and_suggests_v_min_v_max():
    # Pendulum's rewards are <= 0 and its returns about -1000: a support of [0.5, 1] has all the target mass below it
    model = FastTD3(
        "MlpPolicy",
        pendulum(n_envs=4),
        seed=0,
        **{**SMALL, "v_min": 0.5, "v_max": 1.0},
        learning_starts=40,
        strict_support=True,
    )
    with pytest.raises(TrainingDivergedError, match=r"of the critic targets' mass fell below the support \[v_min=0.5"):
        model.learn(1200)
    assert model._monitor.statistics.count("target_mass_below_support") >= 100


def test_the_health_check_makes_no_host_sync_per_step(monkeypatch):
    model = small_model(learning_starts=0)
    model.learn(40)

    def forbidden(*args, **kwargs):
        raise AssertionError("host synchronisation in train()")

    for name in ("item", "tolist", "cpu", "numpy", "__bool__", "__int__", "__float__"):
        monkeypatch.setattr(th.Tensor, name, forbidden)
    model.train(gradient_steps=8, batch_size=64)


# ---------------------------------------------------------------------------------------- refused inputs


class NoFeatures(nn.Module):
    pass


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(learning_rate=0.0), r"learning_rate must be a number > 0 \(got 0.0\)"),
        (dict(learning_rate="fast"), r"learning_rate must be a number > 0 \(got 'fast'\)"),
        (dict(buffer_size=0), r"buffer_size must be an integer >= 1 \(got 0\)"),
        (dict(buffer_size=10.5), r"buffer_size must be an integer >= 1 \(got 10.5\)"),
        (dict(learning_starts=-1), r"learning_starts must be an integer >= 0"),
        (dict(batch_size=0), r"batch_size must be an integer >= 1 \(got 0\)"),
        (dict(batch_size=True), r"batch_size must be an integer >= 1 \(got True\)"),
        (dict(tau=1.5), r"tau must be a number in \[0, 1\] \(got 1.5\)"),
        (dict(gamma=0.0), r"gamma must be a number in \(0, 1\] \(got 0.0\)"),
        (dict(gamma=1.01), r"gamma must be a number in \(0, 1\]"),
        (dict(train_freq=0), r"train_freq must be an integer >= 1 \(got 0\)"),
        (dict(train_freq=(2, "episodes")), r"train_freq must be an integer >= 1 or \(integer >= 1, 'step' or 'episode'\)"),
        (dict(gradient_steps=-2), r"gradient_steps must be an integer >= -1"),
        (dict(max_grad_norm=0.0), r"max_grad_norm must be a number > 0 \(got 0.0\)"),
        (dict(n_steps=0), r"n_steps must be an integer >= 1 \(got 0\)"),
        (dict(policy_delay=0), r"policy_delay must be an integer >= 1"),
        (dict(target_policy_noise=-0.1), r"target_policy_noise must be a number >= 0"),
        (dict(target_noise_clip=-1.0), r"target_noise_clip must be a number >= 0"),
        (dict(std_min=-0.1), r"std_min must be a number >= 0"),
        (dict(std_min=0.5, std_max=0.1), r"std_min must not exceed std_max"),
        (dict(num_atoms=1), r"num_atoms must be an integer >= 2 \(got 1\)"),
        (dict(v_min=10.0, v_max=-10.0), r"v_min must be smaller than v_max"),
        (dict(v_min=float("-inf"), v_max=1.0), r"v_min and v_max must be finite"),
        (dict(v_min=-1.0, v_max=float("nan")), r"v_max must be a number \(got nan\)"),
        (dict(v_min="auto", v_max=10.0), r"v_min and v_max must both be 'auto' \(a support fitted to the rewards seen\)"),
        (dict(policy_kwargs=dict(critic_initial_value=0.0)), r"critic_initial_value'\] needs a fixed support"),
        (dict(use_cdq="yes"), r"use_cdq must be one of True, False \(got 'yes'\)"),
        (dict(normalize_obs=1), r"normalize_obs must be one of True, False \(got 1\)"),
        (dict(amp="fp16"), r"amp must be one of True, False, 'auto' \(got 'fp16'\)"),
        (dict(compile="fastest"), r"compile must be one of True, False, 'default'"),
        (dict(stats_window_size=0), r"stats_window_size must be an integer >= 1"),
        (dict(verbose=-1), r"verbose must be an integer >= 0"),
        (dict(seed=-3), r"seed must be an integer >= 0"),
        (dict(tensorboard_log=3), r"tensorboard_log must be a folder path or None"),
        (dict(action_noise=0.1), r"action_noise must be an SB3 ActionNoise or None"),
        (
            dict(policy="CnnPolicy"),
            r"policy must be one of \['MlpPolicy', 'MultiInputPolicy', 'SimbaV2MultiInputPolicy', 'SimbaV2Policy'\]",
        ),
        (dict(policy_kwargs=[32]), r"policy_kwargs must be a dict or None"),
        (dict(policy_kwargs=dict(net_arch=[64, 0])), r"policy_kwargs\['net_arch'\] must be a list of layer sizes"),
        (dict(policy_kwargs=dict(net_arch=dict(pi=[64], vf=[64]))), r"net_arch'\] must be a list of layer sizes"),
        (dict(policy_kwargs=dict(net_arch="big")), r"net_arch'\] must be a list of layer sizes"),
        (
            dict(policy_kwargs=dict(activation_fn="relu")),
            r"activation_fn'\] must be a subclass of torch.nn.modules",
        ),
        (
            dict(policy_kwargs=dict(optimizer_class=nn.Linear)),
            r"optimizer_class'\] must be a subclass of torch.optim",
        ),
        (dict(policy_kwargs=dict(features_extractor_class=NoFeatures)), r"features_extractor_class'\] must be a subclass"),
        (dict(policy_kwargs=dict(n_critics=0)), r"policy_kwargs\['n_critics'\] must be an integer >= 1"),
        (dict(policy_kwargs=dict(learning_rate_end=-1e-4)), r"learning_rate_end'\] must be a number >= 0"),
        (dict(policy_kwargs=dict(actor_learning_rate=0)), r"actor_learning_rate'\] must be a number > 0"),
        (dict(policy_kwargs=dict(fuse_linear_relu="auto")), r"fuse_linear_relu'\] must be one of True, False, None"),
        (dict(policy_kwargs=dict(actor_keys="state")), r"actor_keys'\] must be a list of observation keys"),
        (
            dict(policy_kwargs=dict(net_arch_pi=[64])),
            r"policy_kwargs has keys \['net_arch_pi'\] that FastTD3Policy does",
        ),
        (dict(replay_buffer_kwargs=dict(gamma=0.9)), r"replay_buffer_kwargs must not set \['gamma'\]"),
    ],
)
def test_each_invalid_argument_is_refused_naming_it_before_the_env_is_made(kwargs, message):
    arguments = {"policy": "MlpPolicy", **kwargs}
    with pytest.raises(ValueError, match=message):
        FastTD3(arguments.pop("policy"), "NoSuchEnv-v0", **arguments)


def test_all_problems_of_a_call_are_reported_at_once():
    with pytest.raises(ValueError) as caught:
        FastTD3("MlpPolicy", "NoSuchEnv-v0", batch_size=0, tau=2.0, num_atoms=0)
    assert str(caught.value).count(" must be ") == 3


class GrowingObservationEnv(BatchedPendulumEnv):
    """A tensor-step env whose observations gain a feature after a few steps (a bug that would corrupt the buffer)."""

    def _step_tensors(self, actions):
        obs, rewards, terminations, truncations, final_obs = super()._step_tensors(actions)
        if int(self._elapsed.max()) >= 3:
            obs = final_obs = th.cat([obs, obs[:, :1]], dim=1)
        return obs, rewards, terminations, truncations, final_obs


def test_env_problems_are_refused():
    with pytest.raises(AssertionError, match="Continuous action space must have a finite lower and upper bound"):
        FastTD3("MlpPolicy", DummyVecEnv([UnboundedActionEnv]))
    model = FastTD3("MlpPolicy", GrowingObservationEnv(2), learning_starts=0, **SMALL)
    with pytest.raises(ValueError, match=r"observation of shape \(2, 4\) from step_tensors\(\).*has shape \(3,\)"):
        model.learn(20)
    assert model.num_timesteps == 2 * 2  # refused before the step that changed shape was stored


def test_save_load_keeps_the_rng_and_rollout_state(tmp_path):
    model = small_model(make_vec_env("Pendulum-v1", n_envs=2, seed=0), FastTD3, learning_starts=20)
    model.learn(60)
    th.manual_seed(123)
    expected = th.rand(3)
    th.manual_seed(123)
    model.save(tmp_path / "model.zip")
    th.manual_seed(7)  # loading restores the generators' states at save time
    FastTD3.load(tmp_path / "model.zip")
    assert th.equal(th.rand(3), expected)
    loaded = FastTD3.load(tmp_path / "model.zip", env=make_vec_env("Pendulum-v1", n_envs=2, seed=0))
    assert_same_state(model.get_parameters(), loaded.get_parameters())
