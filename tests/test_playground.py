"""The MuJoCo Playground backend on CPU (offline dm_control-suite task; JAX compilation takes minutes)."""

import numpy as np
import pytest
import torch as th

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common.evaluation import evaluate_batched

pytest.importorskip("mujoco_playground")
jax = pytest.importorskip("jax")

from sb3_fasttd3.envs.playground import make_playground_env  # noqa: E402

pytestmark = pytest.mark.slow
N_ENVS, EPISODE_LENGTH = 4, 6


@pytest.fixture(scope="module")
def cheetah():
    # One env for the module: each instance compiles its own step
    return make_playground_env("CheetahRun", n_envs=N_ENVS, seed=0, episode_length=EPISODE_LENGTH)


def test_final_observations_are_the_pre_reset_states(cheetah):
    obs = cheetah.reset_tensors()
    assert obs.shape == (N_ENVS, 17) and obs.dtype == th.float32
    rng = np.random.default_rng(0)
    for t in range(1, 2 * EPISODE_LENGTH + 1):
        state_before = cheetah._state
        actions = th.as_tensor(rng.uniform(-1, 1, size=(N_ENVS, 6)), dtype=th.float32)
        step = cheetah.step_tensors(actions)
        # The env's own step from the state before: its observation is the final observation
        expected = cheetah.step_without_reset(state_before, jax.numpy.asarray(actions.numpy()))
        np.testing.assert_allclose(step.final_observations.numpy(), np.asarray(expected.obs), atol=1e-5)
        np.testing.assert_allclose(step.rewards.numpy(), np.asarray(expected.reward), atol=1e-5)
        ended = t % EPISODE_LENGTH == 0
        assert step.truncations.all() == ended and not step.terminations.any()
        if ended:
            # Reset: a fresh start, not the final state
            assert (step.observations - step.final_observations).abs().max() > 1e-3
            assert step.episode_lengths.tolist() == [EPISODE_LENGTH] * N_ENVS
        else:
            assert th.equal(step.observations, step.final_observations)


def test_fasttd3_learns_on_playground_and_evaluates_batched(cheetah):
    model = FastTD3(
        "MlpPolicy",
        cheetah,
        batch_size=64,
        learning_starts=16,
        n_steps=3,
        v_min=-10.0,
        v_max=10.0,
        policy_kwargs=dict(net_arch=[32, 32]),
        seed=0,
    )
    model.learn(4 * 12)
    assert model._env_stepper.uses_tensor_step and model._n_updates == 2 * (12 - 4)
    mean, _ = evaluate_batched(model, cheetah)
    assert np.isfinite(mean)
