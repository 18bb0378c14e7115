"""Tiny deterministic envs for the tests."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class CounterEnv(gym.Env):
    """Observation ``[t, episode]``; the episode terminates after ``terminate_at`` steps
    (if set), and optionally emits a NaN observation or reward at global step ``nan_at``."""

    def __init__(self, terminate_at: int | None = None, nan_at: int | None = None, nan_in: str = "obs"):
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Box(-2.0, 2.0, (1,), np.float32)
        self.terminate_at, self.nan_at, self.nan_in = terminate_at, nan_at, nan_in
        self.t, self.episode, self.global_step = 0, 0, 0

    def _obs(self) -> np.ndarray:
        return np.array([self.t, self.episode], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.episode += 1
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        self.global_step += 1
        obs, reward = self._obs(), -float(np.abs(action).sum())
        if self.nan_at is not None and self.global_step == self.nan_at:
            if self.nan_in == "obs":
                obs[0] = np.nan
            else:
                reward = float("nan")
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        return obs, reward, terminated, False, {}


class ImageEnv(gym.Env):
    observation_space = spaces.Box(0, 255, (32, 32, 3), np.uint8)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}
