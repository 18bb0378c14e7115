"""The tests' envs: tiny deterministic ones, Pendulum variants, and the vectorised envs the tests train on."""

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

# ---------------------------------------------------------------------------------------- vectorised envs


def pendulum(n_envs: int = 2, seed: int = 0):
    return make_vec_env("Pendulum-v1", n_envs=n_envs, seed=seed)


def counter_env(n_envs: int = 2, max_steps: int = 5, **env_kwargs) -> DummyVecEnv:
    """Counter envs; ``env_kwargs`` apply to env index 1 only."""

    def make(index):
        return lambda: Monitor(TimeLimit(CounterEnv(**(env_kwargs if index == 1 else {})), max_steps))

    return DummyVecEnv([make(i) for i in range(n_envs)])


def noisy_pendulum(n_envs: int = 2, seed: int = 0, noise_std: float = 0.2):
    """Pendulum with a noisy actor observation ``state`` and the true state as the critic-only ``privileged_state``."""
    return make_vec_env(
        "Pendulum-v1", n_envs=n_envs, seed=seed, wrapper_class=NoisyPendulum, wrapper_kwargs={"noise_std": noise_std}
    )


def space_env(observation_space, action_space=None, n_envs=2):
    return DummyVecEnv([lambda: SpaceEnv(observation_space, action_space) for _ in range(n_envs)])


# ---------------------------------------------------------------------------------------- envs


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


class ConstantRewardEnv(gym.Env):
    """Reward 1 at every step, episodes of exactly ``length`` steps (terminated)."""

    def __init__(self, length: int = 20):
        self.observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.length, self.t = length, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), 1.0, self.t >= self.length, False, {}


class SpaceEnv(gym.Env):
    """Random observations of any space; reward -|action - target| so that learning changes the weights."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box | None = None, episode_length: int = 8):
        self.observation_space = observation_space
        self.action_space = action_space or spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.episode_length = episode_length
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        assert self.action_space.contains(np.asarray(action, dtype=np.float32)), action
        self.t += 1
        reward = -float(np.abs(np.asarray(action) - 0.5).sum())
        return self.observation_space.sample(), reward, False, self.t >= self.episode_length, {}


class NoisyPendulum(gym.ObservationWrapper):
    """Pendulum whose actor observation ``state`` is noisy, with the true state as ``privileged_state``."""

    def __init__(self, env: gym.Env, noise_std: float = 0.2):
        super().__init__(env)
        self.noise_std = noise_std
        box = env.observation_space
        self.observation_space = spaces.Dict(
            {
                "state": spaces.Box(-np.inf, np.inf, box.shape, np.float32),
                "privileged_state": box,
            }
        )

    def observation(self, observation):
        noise = self.np_random.normal(0.0, self.noise_std, size=observation.shape)
        return {"state": (observation + noise).astype(np.float32), "privileged_state": observation}


# ---------------------------------------------------------------------------------------- recording


@dataclass
class Transition:
    """One env's transition; ``obs_id`` and ``next_obs_id`` identify its observation and its true next one."""

    obs_id: int
    reward: float
    next_obs_id: int
    terminated: bool
    truncated: bool


class TransitionRecorder(gym.Wrapper):
    """
    Keeps every transition of its env, in order: ``transitions[i]`` acted on ``observations[i]`` and led to
    ``next_observations[i]`` (the true final observation where an episode ended). A reset in the middle of an
    episode (``learn()``'s first) ends it truncated, as the replay buffer does.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.transitions: list[Transition] = []
        self.observations: list = []
        self.next_observations: list = []
        self._obs = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.transitions and not (self.transitions[-1].terminated or self.transitions[-1].truncated):
            self.transitions[-1].truncated = True
        self._obs = obs
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        index = len(self.transitions)
        self.transitions.append(Transition(index, float(reward), index, bool(terminated), bool(truncated)))
        self.observations.append(self._obs)
        self.next_observations.append(obs)
        self._obs = obs
        return obs, reward, terminated, truncated, info


def recorded(vec_env: DummyVecEnv) -> list[TransitionRecorder]:
    """:return: The recorders of ``vec_env``'s envs (made with ``wrapper_class=TransitionRecorder``, outermost)."""
    assert all(isinstance(env, TransitionRecorder) for env in vec_env.envs)
    return list(vec_env.envs)


# ---------------------------------------------------------------------------------------- envs that are refused


class ImageEnv(gym.Env):
    observation_space = spaces.Box(0, 255, (32, 32, 3), np.uint8)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class ImageDictEnv(gym.Env):
    observation_space = spaces.Dict(
        {"state": spaces.Box(-1, 1, (3,), np.float32), "camera": spaces.Box(0, 255, (16, 16, 3), np.uint8)}
    )
    action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class UnboundedActionEnv(gym.Env):
    observation_space = spaces.Box(-1, 1, (3,), np.float32)
    action_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
