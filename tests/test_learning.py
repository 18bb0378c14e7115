"""FastTD3 and FastSAC really learn: small networks solve Pendulum-v1 within a test-suite budget."""

import pytest
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.envs import BatchedPendulumEnv
from tests.helpers import PENDULUM, StopWhenSolved, assert_solves_pendulum, pendulum_eval_env


@pytest.mark.slow
def test_pendulum_is_solved_through_a_dummy_vec_env():
    model = FastTD3("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=16, seed=0), seed=0, **PENDULUM)
    assert_solves_pendulum(model, seed=0)


@pytest.mark.slow
def test_pendulum_is_solved_through_the_tensor_step_path():
    # Trained on the batched torch port, evaluated on gymnasium's Pendulum-v1
    model = FastTD3("MlpPolicy", BatchedPendulumEnv(num_envs=16, seed=1), seed=1, **PENDULUM)
    assert_solves_pendulum(model, seed=1)


@pytest.mark.slow
def test_fastsac_solves_pendulum():
    # Its own entry (hyperparams/fastsac.yml): FastTD3's settings, the temperature learned from 0.001
    model = FastSAC("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=16, seed=0), seed=0, **PENDULUM)
    assert_solves_pendulum(model, seed=0)


@pytest.mark.parametrize("stop_above, expected_transitions", [(-float("inf"), 320), (float("inf"), 960)])
def test_learning_tests_stop_at_the_first_evaluation_that_beats_the_bar(stop_above, expected_transitions):
    model = FastTD3("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=16, seed=0), seed=0, batch_size=32, learning_starts=32)
    stop = StopWhenSolved(pendulum_eval_env(seed=0), stop_above=stop_above, check_every=320)
    model.learn(960, callback=stop)
    assert model.num_timesteps == expected_transitions
