"""A batch of pendulums computed with torch: the tensor-step protocol's reference env."""

import math

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_fasttd3.common.vec_env import TensorVecEnv


class BatchedPendulumEnv(TensorVecEnv):
    """
    ``num_envs`` copies of gymnasium's ``Pendulum-v1`` stepped together as torch tensors on
    ``device`` (same dynamics, reward, spaces and 200-step time limit; float32 state).

    It implements the tensor-step protocol (the rollout never touches numpy) and SB3's numpy
    ``VecEnv`` API. Use it as the template for wrapping a GPU simulator: implement
    ``_reset_tensors`` and ``_step_tensors`` with auto-reset that keeps the true final observation.

    :param num_envs: Number of pendulums
    :param device: Device of the simulation
    :param max_episode_steps: Time limit (episodes are truncated, never terminated)
    :param seed: Seed of the batch's random generator (initial states)
    """

    max_speed, max_torque, dt, gravity, mass, length = 8.0, 2.0, 0.05, 10.0, 1.0, 1.0

    def __init__(
        self, num_envs: int = 64, device: th.device | str = "cpu", max_episode_steps: int = 200, seed: int | None = None
    ):
        high = np.array([1.0, 1.0, self.max_speed], dtype=np.float32)
        super().__init__(
            num_envs,
            spaces.Box(-high, high, dtype=np.float32),
            spaces.Box(-self.max_torque, self.max_torque, (1,), np.float32),
            device,
        )
        self.max_episode_steps = max_episode_steps
        self._generator = th.Generator(device=self.tensor_device)
        if seed is not None:
            self._generator.manual_seed(seed)
        self._theta = th.zeros(num_envs, device=self.tensor_device)
        self._theta_dot = th.zeros(num_envs, device=self.tensor_device)
        self._elapsed = th.zeros(num_envs, dtype=th.long, device=self.tensor_device)

    def _random_states(self) -> tuple[th.Tensor, th.Tensor]:
        """Initial angles in [-pi, pi] and velocities in [-1, 1], one per env."""
        uniform = th.rand((2, self.num_envs), generator=self._generator, device=self.tensor_device) * 2.0 - 1.0
        return uniform[0] * math.pi, uniform[1]

    def _observations(self) -> th.Tensor:
        return th.stack([self._theta.cos(), self._theta.sin(), self._theta_dot], dim=1)

    def _reset_tensors(self, seed: int | None) -> th.Tensor:
        if seed is not None:
            self._generator.manual_seed(seed)
        self._theta, self._theta_dot = self._random_states()
        self._elapsed.zero_()
        return self._observations()

    def _simulator_state(self) -> dict[str, th.Tensor]:
        return {
            "theta": self._theta,
            "theta_dot": self._theta_dot,
            "elapsed": self._elapsed,
            "generator": self._generator.get_state(),
        }

    def _load_simulator_state(self, state: dict[str, th.Tensor]) -> None:
        device = self.tensor_device
        self._theta, self._theta_dot = state["theta"].to(device), state["theta_dot"].to(device)
        self._elapsed = state["elapsed"].to(device)
        self._generator.set_state(state["generator"])

    def _step_tensors(self, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        torque = actions.reshape(self.num_envs).clamp(-self.max_torque, self.max_torque)
        # The angle normalised to [-pi, pi)
        angle = (self._theta + math.pi) % (2 * math.pi) - math.pi
        costs = angle.square() + 0.1 * self._theta_dot.square() + 0.001 * torque.square()
        acceleration = 3 * self.gravity / (2 * self.length) * self._theta.sin() + 3.0 / (self.mass * self.length**2) * torque
        self._theta_dot = (self._theta_dot + acceleration * self.dt).clamp(-self.max_speed, self.max_speed)
        self._theta = self._theta + self._theta_dot * self.dt
        self._elapsed += 1
        final_observations = self._observations()

        truncations = self._elapsed >= self.max_episode_steps
        terminations = th.zeros_like(truncations)
        # Auto-reset without a host sync: fresh states are drawn for every env and kept where one ended
        reset_theta, reset_theta_dot = self._random_states()
        self._theta = th.where(truncations, reset_theta, self._theta)
        self._theta_dot = th.where(truncations, reset_theta_dot, self._theta_dot)
        self._elapsed = th.where(truncations, 0, self._elapsed)
        return self._observations(), -costs, terminations, truncations, final_observations
