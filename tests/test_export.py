"""Exported policies (TorchScript, ONNX) give model.predict's deterministic actions, normaliser and rescaling included."""

import pathlib
import subprocess
import sys

import numpy as np
import onnxruntime
import pytest
import torch as th
from gymnasium import spaces

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.export import export_onnx, export_torchscript, exported_inputs
from tests.envs import noisy_pendulum, pendulum, space_env
from tests.helpers import SMALL, SMALL_SIMBA, SMALL_SPACE_ENV, small_model

MIXED = spaces.Dict(
    {
        "state": spaces.Box(-5, 5, (4,), np.float32),
        "privileged_state": spaces.Box(-5, 5, (3,), np.float32),
        "mode": spaces.Discrete(3),
    }
)


def random_obs(model, batch: int, seed: int):
    rng = np.random.default_rng(seed)
    space = model.observation_space
    if not isinstance(space, spaces.Dict):
        return rng.normal(size=(batch, *space.shape)).astype(np.float32) * 3
    obs = {}
    for key, part in space.spaces.items():
        obs[key] = (
            rng.integers(0, part.n, size=batch)
            if isinstance(part, spaces.Discrete)
            else rng.normal(size=(batch, *part.shape)).astype(np.float32) * 3
        )
    return obs


def exported_actions(kind: str, path, model, obs) -> np.ndarray:
    inputs = [obs] if not isinstance(obs, dict) else [obs[key] for key in exported_inputs(model)]
    inputs = [np.asarray(value, dtype=np.float32) for value in inputs]
    if kind == "torchscript":
        policy = th.jit.load(str(path))
        with th.no_grad():
            return policy(*(th.as_tensor(value) for value in inputs)).numpy()
    session = onnxruntime.InferenceSession(str(path))
    return session.run(None, dict(zip(exported_inputs(model), inputs)))[0]


def make_model(algorithm, observations: str, policy: str):
    config = SMALL_SIMBA if policy == "SimbaV2Policy" else SMALL
    if observations == "flat":
        return small_model(pendulum(), algorithm, policy=policy, config=config, learning_starts=20)
    if observations == "asymmetric":
        policy = policy.replace("Policy", "MultiInputPolicy") if policy != "MlpPolicy" else "MultiInputPolicy"
        return small_model(noisy_pendulum(), algorithm, policy=policy, config=config, learning_starts=20)
    return small_model(space_env(MIXED, spaces.Box(-2.0, 3.0, (2, 2), np.float32)), algorithm, config=SMALL_SPACE_ENV)


@pytest.mark.parametrize("kind", ["torchscript", "onnx"])
@pytest.mark.parametrize(
    "algorithm, observations, policy",
    [
        (FastTD3, "flat", "MlpPolicy"),
        (FastTD3, "asymmetric", "MlpPolicy"),
        (FastTD3, "mixed", "MlpPolicy"),
        (FastSAC, "flat", "MlpPolicy"),
        (FastSAC, "asymmetric", "MlpPolicy"),
        (FastTD3, "flat", "SimbaV2Policy"),
    ],
    ids=lambda value: value.__name__ if isinstance(value, type) else value,
)
def test_exported_policy_gives_the_deterministic_actions(tmp_path, kind, algorithm, observations, policy):
    model = make_model(algorithm, observations, policy)
    export = export_torchscript if kind == "torchscript" else export_onnx
    for round_ in range(2):  # and again after training further: the export follows the weights and the normaliser
        model.learn(60, reset_num_timesteps=round_ == 0)
        path = export(model, tmp_path / f"policy{round_}.{'pt' if kind == 'torchscript' else 'onnx'}")
        for batch in (7, 1):
            obs = random_obs(model, batch, seed=batch + round_)
            expected, _ = model.predict(obs, deterministic=True)
            actions = exported_actions(kind, path, model, obs)
            np.testing.assert_allclose(actions, expected.reshape(batch, *model.action_space.shape), atol=1e-5, rtol=1e-5)
    # The critic-only key is not an input of the deployed policy
    if observations == "asymmetric":
        assert exported_inputs(model) == ["state"]


EXAMPLE = pathlib.Path(__file__).parent.parent / "examples" / "run_exported_policy.py"

# Runs the example's loader in a Python where this package, SB3 and gymnasium (and, for ONNX, torch)
# cannot be imported: what a robot's computer has.
WITHOUT_TRAINING_PACKAGES = """
import runpy, sys
import numpy as np
blocked = ["sb3_fasttd3", "stable_baselines3", "gymnasium", "onnxruntime" if sys.argv[1] == "torchscript" else "torch"]
for name in blocked:
    sys.modules[name] = None
example = runpy.run_path(sys.argv[2])
inputs = np.load(sys.argv[3])
policy = example["load_policy"](sys.argv[4])
np.save(sys.argv[5], policy(*[inputs[key] for key in inputs.files]))
sys.argv = ["run_exported_policy.py", sys.argv[4], "--obs-dim", *sys.argv[6:], "--calls", "3"]
example["main"]()
"""


@pytest.mark.parametrize("kind", ["torchscript", "onnx"])
def test_example_runs_the_exported_policy_without_the_training_packages(tmp_path, kind):
    model = make_model(FastTD3, "asymmetric", "MlpPolicy")
    model.learn(60)
    path = tmp_path / ("policy.pt" if kind == "torchscript" else "policy.onnx")
    (export_torchscript if kind == "torchscript" else export_onnx)(model, path)
    obs = random_obs(model, 5, seed=3)
    np.savez(tmp_path / "inputs.npz", **{key: obs[key] for key in exported_inputs(model)})
    dims = [str(model.observation_space[key].shape[0]) for key in exported_inputs(model)]
    script = [sys.executable, "-c", WITHOUT_TRAINING_PACKAGES, kind, str(EXAMPLE), str(tmp_path / "inputs.npz")]
    result = subprocess.run(
        [*script, str(path), str(tmp_path / "actions.npy"), *dims], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "us per call" in result.stdout
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(np.load(tmp_path / "actions.npy"), expected, atol=1e-5, rtol=1e-5)
