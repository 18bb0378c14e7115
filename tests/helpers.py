"""
The tests' shared configurations, model factory, assertions and references (envs: ``tests/envs.py``).

A config is a dict of constructor arguments; :func:`small_model` builds a model from one, with overrides.
"""

from collections.abc import Callable

import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv

from sb3_fasttd3 import FastSAC, FastTD3
from tests.envs import Transition, pendulum

# ---------------------------------------------------------------------------------------- configs

#: Small networks and batches on a support wide enough for the tests' few hundred transitions
SMALL = dict(batch_size=64, num_atoms=11, v_min=-100.0, v_max=100.0, policy_kwargs=dict(net_arch=[32, 32]))
#: SMALL on Pendulum's support: its discounted returns lie in [-1600, 0] (rewards in [-16.3, 0], gamma 0.99)
SMALL_PENDULUM = {**SMALL, "num_atoms": 21, "v_min": -1600.0, "v_max": 0.0, "learning_starts": 32}
#: SMALL on the support of :class:`tests.envs.SpaceEnv`'s returns (rewards -|action - 0.5|, episodes of 8 steps)
SMALL_SPACE_ENV = {**SMALL, "learning_starts": 16, "v_min": -20.0, "v_max": 5.0}
#: SMALL with SimbaV2 networks: a block of 32 for the actor, two for each critic
SMALL_SIMBA = {**SMALL, "learning_starts": 20, "policy_kwargs": dict(net_arch=dict(pi=[32], qf=[32, 32]))}
#: The exact-resume runs (tests/resume_check.py): reward scaling on, so that its state is saved and restored too
RESUME = {**SMALL, "learning_starts": 40, "normalize_reward": True}
#: The distributed runs (tests/distributed_check.py): RESUME's, with a batch that two ranks share
DISTRIBUTED = {**RESUME, "batch_size": 32, "seed": 3}
#: Wider networks and batches, for comparing bf16 and compiled steps against float32 eager ones
ACCELERATION = dict(
    batch_size=128, num_atoms=21, v_min=-200.0, v_max=50.0, learning_starts=0, policy_kwargs=dict(net_arch=[64, 64])
)
#: The learning tests' Pendulum settings. Measured over seeds 0-4 on a 2-core CPU (benchmarks/README.md):
#: -135 to -214 after 20k transitions
PENDULUM = dict(
    batch_size=512,
    # Pendulum's discounted returns lie in [-1600, 0] (rewards in [-16.3, 0], gamma 0.99)
    v_min=-1600.0,
    v_max=0.0,
    policy_kwargs=dict(net_arch=dict(pi=[64, 64], qf=[256, 256])),
)

#: The SB3 behaviours hold for both algorithms of the package
both_algorithms = pytest.mark.parametrize("algorithm", [FastTD3, FastSAC], ids=["FastTD3", "FastSAC"])


def small_model(
    env=None, algorithm=FastTD3, *, policy: str | None = None, config: dict = SMALL, seed: int | None = 0, **kwargs
):
    """
    :param env: The env (Pendulum-v1 x 2 by default)
    :param policy: The policy (by default ``MultiInputPolicy`` for Dict observations, else ``MlpPolicy``)
    :param config: The constructor arguments, which ``kwargs`` override
    :return: A model of ``algorithm``
    """
    env = pendulum() if env is None else env
    if policy is None:
        policy = "MultiInputPolicy" if isinstance(getattr(env, "observation_space", None), spaces.Dict) else "MlpPolicy"
    return algorithm(policy, env, seed=seed, **{**config, **kwargs})


# ---------------------------------------------------------------------------------------- assertions and probes


def assert_same_state(a, b) -> None:
    """Exact equality of nested state dicts / tensors."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            assert_same_state(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same_state(x, y)
    elif isinstance(a, th.Tensor):
        assert th.equal(a.cpu(), b.cpu())
    else:
        assert a == b


def actor_input_size(model) -> int:
    """:return: The number of input features of the actor's first layer."""
    return next(module for module in model.actor.modules() if isinstance(module, th.nn.Linear)).in_features


def parameters(module: th.nn.Module) -> list[th.Tensor]:
    """:return: Copies of ``module``'s parameters, to compare with after training."""
    return [p.detach().clone() for p in module.parameters()]


def changed(before: list[th.Tensor], module: th.nn.Module) -> bool:
    """:return: Whether any parameter of ``module`` differs from its copy in ``before``."""
    return any(not th.equal(a, b) for a, b in zip(before, module.parameters()))


class RecordingLogger(Logger):
    """An SB3 logger that writes nothing and keeps the values of every dump."""

    def __init__(self):
        super().__init__(folder=None, output_formats=[])
        self.dumps: list[dict[str, float]] = []

    def dump(self, step: int = 0) -> None:
        self.dumps.append(dict(self.name_to_value))
        super().dump(step)

    def values(self, key: str) -> list:
        """:return: The value of ``key`` in each dump that has it, in order."""
        return [dump[key] for dump in self.dumps if key in dump]

    def logged_keys(self) -> set[str]:
        """:return: Every key dumped."""
        return set().union(*self.dumps)


# ---------------------------------------------------------------------------------------- n-step reference


def reference_n_step(history: list[Transition], index: int, n_steps: int, gamma: float):
    """:return: The n-step target (return, next observation id, discount) of ``history[index]``, from one env's
    transitions in a plain list"""
    ret, last = 0.0, index
    for k in range(n_steps):
        if index + k >= len(history):
            break  # the newest transition: bootstrap from the latest observation
        transition = history[index + k]
        ret += gamma**k * transition.reward
        last = index + k
        if transition.terminated or transition.truncated:
            break
    k_eff = last - index + 1
    discount = 0.0 if history[last].terminated else gamma**k_eff
    return ret, history[last].next_obs_id, discount


# ---------------------------------------------------------------------------------------- learning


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
