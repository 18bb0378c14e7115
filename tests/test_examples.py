"""The example scripts run end to end (tiny budgets)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_fasttd3 import FastTD3

REPOSITORY = Path(__file__).resolve().parent.parent
EXAMPLES = REPOSITORY / "examples"


def run_example(script: str, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    # The package of this checkout (the installed one in CI, where they are the same)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPOSITORY)}
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result


@pytest.mark.slow
def test_train_mujoco_example(tmp_path):
    result = run_example("train_mujoco.py", ["--env", "Pendulum-v1", "--timesteps", "480", "--save-path", "p.zip"], tmp_path)
    assert "Pendulum-v1: 480 transitions" in result.stdout
    assert FastTD3.load(tmp_path / "p.zip").num_timesteps == 480


@pytest.mark.slow
def test_train_asymmetric_humanoid_example(tmp_path):
    pytest.importorskip("envpool")
    result = run_example("train_asymmetric_humanoid.py", ["--timesteps", "768", "--save-path", "t1.zip"], tmp_path)
    assert "actor keys ['state'], critic-only keys ['privileged_state']" in result.stdout
    model = FastTD3.load(tmp_path / "t1.zip")
    assert model.num_timesteps == 768 and model._n_updates == 2 * (768 - 640) // 64


@pytest.mark.slow
def test_train_distributed_example_under_torchrun(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPOSITORY)}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", str(EXAMPLES / "train_distributed.py")]
    command += ["--env", "Pendulum-v1", "--timesteps", "480", "--threads", "1", "--save-path", "p.zip"]
    result = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    # Rank 0 alone printed and saved
    assert result.stdout.count("Training FastTD3 on Pendulum-v1: 2 ranks x 16 envs") == 1
    assert result.stdout.count("Pendulum-v1: 2 x 480 transitions") == 1
    assert sorted(path.name for path in tmp_path.iterdir()) == ["p.zip"]
    assert FastTD3.load(tmp_path / "p.zip").num_timesteps == 480
