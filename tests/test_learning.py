"""FastTD3 and FastSAC really learn: small networks solve Pendulum-v1 within a test-suite budget."""

from collections.abc import Callable

import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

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


class StopWhenSolved(BaseCallback):
    """
    Stops ``learn`` at the first evaluation, one every ``check_every`` transitions, whose mean return beats
    ``stop_above``, so that a learning test spends only what it needs of its budget. The test's own verdict
    comes from a separate evaluation afterwards (other seeds, a lower bar), whether it stopped or not.

    :param eval_env: Environment of the evaluations (10 deterministic episodes each)
    :param stop_above: Mean return above which training stops
    :param check_every: Transitions between evaluations
    """

    def __init__(self, eval_env: VecEnv, stop_above: float, check_every: int = 4000):
        super().__init__()
        self.eval_env, self.stop_above, self.check_every = eval_env, stop_above, check_every
        self.next_check = check_every

    def _on_step(self) -> bool:
        if self.num_timesteps < self.next_check:
            return True
        self.next_check += self.check_every
        mean_return, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=10, deterministic=True)
        return mean_return <= self.stop_above


def assert_learns(
    model, make_eval_env: Callable[[int], VecEnv], seed: int, threshold: float, budget: int = 20_000, margin: float = 50.0
) -> None:
    """
    Trains ``model`` for at most ``budget`` transitions (stopping once an evaluation beats ``threshold + margin``),
    then asserts that 10 deterministic episodes on an environment of another seed return more than ``threshold``.

    :param make_eval_env: Builds an evaluation environment from a seed
    """
    model.learn(budget, callback=StopWhenSolved(make_eval_env(200 + seed), stop_above=threshold + margin))
    mean_return, _ = evaluate_policy(model, make_eval_env(100 + seed), n_eval_episodes=10, deterministic=True)
    assert mean_return > threshold, f"mean return {mean_return:.1f} after {model.num_timesteps} transitions"


def pendulum_eval_env(seed: int) -> VecEnv:
    return make_vec_env("Pendulum-v1", n_envs=10, seed=seed)


def assert_solves_pendulum(model, seed: int) -> None:
    assert_learns(model, pendulum_eval_env, seed, threshold=-250.0)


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
