"""FastTD3 really learns: small networks solve Pendulum-v1 within a test-suite budget."""

import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_fasttd3 import FastTD3


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_pendulum_is_solved(seed):
    env = make_vec_env("Pendulum-v1", n_envs=4, seed=seed)
    model = FastTD3(
        "MlpPolicy",
        env,
        batch_size=256,
        # Pendulum's returns lie in [-1600, 0] with gamma 0.99 (rewards in [-16.3, 0])
        v_min=-1600.0,
        v_max=0.0,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], qf=[256, 256])),
        seed=seed,
    )
    model.learn(8000)
    mean_return, _ = evaluate_policy(model, make_vec_env("Pendulum-v1", n_envs=1, seed=100 + seed), n_eval_episodes=10)
    assert mean_return > -250, f"mean return {mean_return:.1f} after 8000 steps"
