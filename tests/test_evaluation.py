"""Batched evaluation gives every env its quota of episodes, as SB3's evaluate_policy does."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common.evaluation import episode_quotas, evaluate_batched
from sb3_fasttd3.common.vec_env import TensorVecEnv


class LengthEnv(TensorVecEnv):
    """Env ``i``'s episodes last ``i + 1`` steps with reward 1 per step: its return is its episode length."""

    def __init__(self, num_envs: int):
        super().__init__(num_envs, spaces.Box(-1, 1, (1,), np.float32), spaces.Box(-1, 1, (1,), np.float32), "cpu")
        self.lengths = th.arange(1, num_envs + 1)
        self.t = th.zeros(num_envs, dtype=th.long)

    def _reset_tensors(self, seed):
        self.t.zero_()
        return th.zeros(self.num_envs, 1)

    def _step_tensors(self, actions):
        self.t += 1
        truncations = self.t >= self.lengths
        self.t = th.where(truncations, 0, self.t)
        obs = th.zeros(self.num_envs, 1)
        return obs, th.ones(self.num_envs), th.zeros_like(truncations), truncations, obs


def test_episode_quotas():
    assert episode_quotas(4, 4) == [1, 1, 1, 1]
    assert episode_quotas(2, 4) == [0, 0, 1, 1]
    assert episode_quotas(6, 4) == [1, 1, 2, 2]
    assert sum(episode_quotas(37, 8)) == 37


@pytest.mark.parametrize("n_eval_episodes, expected", [(4, 2.5), (2, 3.5), (6, 17 / 6), (None, 2.5)])
def test_short_episodes_are_not_favoured(n_eval_episodes, expected):
    env = LengthEnv(4)
    model = FastTD3("MlpPolicy", env, batch_size=8, policy_kwargs=dict(net_arch=[8]))
    mean, std = evaluate_batched(model, env, n_eval_episodes)
    assert mean == pytest.approx(expected)
    # The independent reference: SB3's evaluate_policy on the same envs through their numpy API
    reference, reference_std = evaluate_policy(model, env, n_eval_episodes=n_eval_episodes or 4)
    assert (mean, std) == pytest.approx((reference, reference_std))
