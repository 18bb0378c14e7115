"""Evaluation on batched envs without leaving the device."""

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

from sb3_fasttd3.common.utils import to_device
from sb3_fasttd3.common.vec_env import has_tensor_step


def evaluate_batched(model: BaseAlgorithm, env: VecEnv, n_eval_episodes: int | None = None) -> tuple[float, float]:
    """
    Deterministic evaluation on many envs at once: every env runs one episode (or until
    ``n_eval_episodes`` episodes ended, taking the first episode of each env).

    Tensor-step envs stay on the device (actions from the policy, returns tracked by the env);
    other VecEnvs go through SB3's ``evaluate_policy``. The env is reset first.

    :param model: A trained model (its policy's ``_predict`` gives deterministic scaled actions)
    :param env: The evaluation envs
    :param n_eval_episodes: Number of episodes (default and maximum: one per env)
    :return: Mean and standard deviation of the episode returns
    """
    n_eval_episodes = env.num_envs if n_eval_episodes is None else n_eval_episodes
    if n_eval_episodes > env.num_envs:
        raise ValueError(f"n_eval_episodes={n_eval_episodes} is more than one episode per env ({env.num_envs} envs)")
    if not has_tensor_step(env):
        mean, std = evaluate_policy(model, env, n_eval_episodes=n_eval_episodes, deterministic=True)
        return float(mean), float(std)

    policy = model.policy
    policy.set_training_mode(False)
    obs = env.reset_tensors()  # type: ignore[attr-defined]
    returns = th.full((env.num_envs,), float("nan"), device=env.tensor_device)  # type: ignore[attr-defined]
    finished = th.zeros(env.num_envs, dtype=th.bool, device=returns.device)
    with th.no_grad():
        while int(finished.sum()) < n_eval_episodes:
            actions = policy.unscale_action_tensor(policy._predict(to_device(obs, policy.device), deterministic=True))  # type: ignore[attr-defined]
            step = env.step_tensors(actions)  # type: ignore[attr-defined]
            ended = (step.terminations | step.truncations) & ~finished
            returns = th.where(ended, step.episode_returns, returns)
            finished |= ended
            obs = step.observations
    episode_returns = returns[finished].cpu().numpy()[:n_eval_episodes]
    return float(np.mean(episode_returns)), float(np.std(episode_returns))
