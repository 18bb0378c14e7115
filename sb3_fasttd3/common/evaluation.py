"""Evaluation on batched envs without leaving the device."""

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

from sb3_fasttd3.common.utils import to_device
from sb3_fasttd3.common.vec_env import has_tensor_step


def episode_quotas(n_eval_episodes: int, n_envs: int) -> list[int]:
    """
    :return: How many episodes each env runs so that ``n_eval_episodes`` are evaluated: the same
        share for every env, the remainder one each for the first envs (as SB3's ``evaluate_policy``),
        so that short episodes are not favoured over long ones
    """
    return [(n_eval_episodes + index) // n_envs for index in range(n_envs)]


def evaluate_batched(model: BaseAlgorithm, env: VecEnv, n_eval_episodes: int | None = None) -> tuple[float, float]:
    """
    Deterministic evaluation on many envs at once. Each env runs its quota of episodes
    (:func:`episode_quotas`; by default one episode per env), so that the result does not depend
    on which episodes finish first.

    Tensor-step envs stay on the device (actions from the policy, returns tracked by the env);
    other VecEnvs go through SB3's ``evaluate_policy``. The env is reset first.

    :param model: A trained model (its policy's ``_predict`` gives deterministic scaled actions)
    :param env: The evaluation envs
    :param n_eval_episodes: Number of episodes (default: one per env)
    :return: Mean and standard deviation of the episode returns
    """
    n_eval_episodes = env.num_envs if n_eval_episodes is None else n_eval_episodes
    if n_eval_episodes < 1:
        raise ValueError(f"n_eval_episodes must be at least 1, got {n_eval_episodes}")
    if not has_tensor_step(env):
        mean, std = evaluate_policy(model, env, n_eval_episodes=n_eval_episodes, deterministic=True)
        return float(mean), float(std)

    policy = model.policy
    policy.set_training_mode(False)
    device = env.tensor_device  # type: ignore[attr-defined]
    quotas = th.as_tensor(episode_quotas(n_eval_episodes, env.num_envs), device=device)
    counts = th.zeros_like(quotas)
    envs = th.arange(env.num_envs, device=device)
    # returns[k, i]: the return of env i's k-th episode (NaN until it ends)
    returns = th.full((int(quotas.max()), env.num_envs), float("nan"), device=device)
    obs = env.reset_tensors()  # type: ignore[attr-defined]
    with th.no_grad():
        while bool((counts < quotas).any()):
            scaled_actions = policy._predict(to_device(obs, policy.device), deterministic=True)  # type: ignore[attr-defined]
            step = env.step_tensors(policy.unscale_action_tensor(scaled_actions))  # type: ignore[attr-defined]
            counted = (step.terminations | step.truncations) & (counts < quotas)
            row = counts.clamp(max=returns.shape[0] - 1)
            returns[row, envs] = th.where(counted, step.episode_returns, returns[row, envs])
            counts += counted.long()
            obs = step.observations
    episode_returns = returns[~returns.isnan()].cpu().numpy()
    return float(np.mean(episode_returns)), float(np.std(episode_returns))
