"""Checkpoints saved by an earlier version of the package (tests/fixtures/make_checkpoints.py) still load, predict
what they predicted when saved, resume training, and hand back their replay buffers."""

import json

import numpy as np
import pytest

from tests.fixtures.make_checkpoints import FIXTURES, FOLDER, fixture_env


@pytest.mark.parametrize("name", list(FIXTURES))
def test_a_fixture_checkpoint_loads_predicts_as_saved_and_resumes(name):
    algorithm, _, _, asymmetric = FIXTURES[name]
    recorded = json.loads((FOLDER / f"{name}.json").read_text())
    observations = recorded["observations"]
    observations = (
        {k: np.array(v, np.float32) for k, v in observations.items()} if asymmetric else np.array(observations, np.float32)
    )
    model = algorithm.load(FOLDER / f"{name}.zip", env=fixture_env(asymmetric, seed=1), device="cpu")
    actions, _ = model.predict(observations, deterministic=True)
    np.testing.assert_allclose(actions, np.array(recorded["actions"]), rtol=0, atol=1e-5)
    model.load_replay_buffer(FOLDER / f"{name}_buffer.pkl")
    assert model.replay_buffer.size() > 0
    updates = model._n_updates
    model.learn(64, reset_num_timesteps=False)
    assert model._n_updates > updates and model.num_timesteps == 200 + 64
