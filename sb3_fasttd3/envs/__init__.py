from sb3_fasttd3.envs.pendulum import BatchedPendulumEnv

__all__ = ["BatchedPendulumEnv"]
