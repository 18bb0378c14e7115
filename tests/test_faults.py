"""Faults during training: a process killed while it saves, a full disk, replay-buffer files of another model."""

import errno
import os
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common import checkpoints
from sb3_fasttd3.common.checkpoints import CheckpointError
from tests.envs import pendulum, space_env
from tests.helpers import small_model

REPOSITORY = Path(__file__).resolve().parent.parent

# A run with a CheckpointCallback every 20 vector steps (40 transitions) that is SIGKILLed in the middle of writing
# its third checkpoint: after the zip's first entry, as a kill can come at any instant of a save
KILLED_DURING_A_CHECKPOINT = """
import os, signal, sys, zipfile
from stable_baselines3.common.callbacks import CheckpointCallback
from tests.helpers import small_model

real_writestr = zipfile.ZipFile.writestr


def writestr_then_die(self, *args, **kwargs):
    real_writestr(self, *args, **kwargs)
    os.kill(os.getpid(), signal.SIGKILL)


class DyingDuringTheThirdSave(CheckpointCallback):
    def _on_step(self):
        if self.n_calls == 3 * self.save_freq:
            zipfile.ZipFile.writestr = writestr_then_die
        return super()._on_step()


small_model(learning_starts=20).learn(400, callback=DyingDuringTheThirdSave(save_freq=20, save_path=sys.argv[1]))
"""


def test_a_process_killed_during_a_checkpoint_leaves_the_last_one_loadable_and_no_temporary_after_resuming(tmp_path):
    folder = tmp_path / "checkpoints"
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPOSITORY)}
    result = subprocess.run(
        [sys.executable, "-c", KILLED_DURING_A_CHECKPOINT, str(folder)], cwd=REPOSITORY, env=environment, capture_output=True
    )
    assert result.returncode == -9, result.stderr[-3000:]  # SIGKILL
    names = sorted(path.name for path in folder.iterdir())
    assert names[1:] == ["rl_model_40_steps.zip", "rl_model_80_steps.zip"]
    assert names[0].startswith(".rl_model_120_steps.zip.sb3-fasttd3-tmp-")  # the killed save's half-written file
    # The last complete checkpoint resumes (loading it clears what the killed save left)
    model = FastTD3.load(folder / "rl_model_80_steps.zip", env=pendulum())
    assert sorted(path.name for path in folder.iterdir()) == ["rl_model_40_steps.zip", "rl_model_80_steps.zip"]
    assert model.num_timesteps == 80
    model.learn(40, reset_num_timesteps=False)
    assert model.num_timesteps == 120 and model._n_updates > 0


def test_a_save_in_progress_is_not_taken_for_an_abandoned_one(tmp_path):
    live = tmp_path / f".model.zip.{checkpoints.TEMPORARY_MARK}{os.getpid()}.abcdefgh.zip"
    dead = tmp_path / f".model.zip.{checkpoints.TEMPORARY_MARK}{2**22 + 12345}.abcdefgh.zip"
    users = tmp_path / ".notes.2024.draft.pkl"  # a user's file that only looks similar
    for path in (live, dead, users):
        path.write_bytes(b"partial")
    assert checkpoints.remove_abandoned_temporaries(tmp_path) == [dead]
    assert live.exists() and users.exists() and not dead.exists()


def test_a_full_disk_during_a_save_keeps_the_previous_files_and_says_so(tmp_path, monkeypatch):
    model = small_model(learning_starts=20).learn(40)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    before = {name: (tmp_path / name).read_bytes() for name in ("model.zip", "buffer.pkl")}
    model.learn(40, reset_num_timesteps=False)

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(zipfile.ZipFile, "writestr", disk_full)
    monkeypatch.setattr(pickle, "dump", disk_full)
    for save, name in ((model.save, "model.zip"), (model.save_replay_buffer, "buffer.pkl")):
        with pytest.raises(OSError, match=rf"No space left on the device to save .*{name} \(the previous {name} is intact\)"):
            save(tmp_path / name)
    monkeypatch.undo()
    assert {name: (tmp_path / name).read_bytes() for name in before} == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["buffer.pkl", "model.zip"]
    assert FastTD3.load(tmp_path / "model.zip").num_timesteps == 40


def test_a_replay_buffer_of_another_model_is_refused(tmp_path):
    model = small_model(learning_starts=20).learn(40)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    # The same observations, other actions: the transitions cannot be this model's
    box = spaces.Box(-1.0, 1.0, (3,), np.float32)
    other = small_model(space_env(box, spaces.Box(-1.0, 1.0, (2,), np.float32)))
    with pytest.raises(CheckpointError, match=r"saved for 2 envs with observations .* and 1-dimensional actions, but this"):
        other.load_replay_buffer(tmp_path / "buffer.pkl")
    # A truncated buffer file
    truncated = tmp_path / "truncated.pkl"
    truncated.write_bytes((tmp_path / "buffer.pkl").read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="truncated or damaged"):
        model.load_replay_buffer(truncated)
