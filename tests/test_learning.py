"""FastTD3 and FastSAC really learn: small networks solve Pendulum-v1 within a test-suite budget."""

import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.envs import BatchedPendulumEnv

# Measured over seeds 0-4 on a 2-core CPU (benchmarks/README.md): -135 to -214 after 20k transitions
PENDULUM = dict(
    batch_size=512,
    # Pendulum's discounted returns lie in [-1600, 0] (rewards in [-16.3, 0], gamma 0.99)
    v_min=-1600.0,
    v_max=0.0,
    policy_kwargs=dict(net_arch=dict(pi=[64, 64], qf=[256, 256])),
)


def assert_solves_pendulum(model, seed: int) -> None:
    model.learn(20_000)
    eval_env = make_vec_env("Pendulum-v1", n_envs=1, seed=100 + seed)
    mean_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True)
    assert mean_return > -250, f"mean return {mean_return:.1f} after 20k transitions"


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
