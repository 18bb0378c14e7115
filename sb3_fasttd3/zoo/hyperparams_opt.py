"""Optuna search space of FastTD3 for ``python -m rl_zoo3.train --algo fasttd3 -optimize``."""

from typing import Any

import optuna

#: Shapes of the value support [v_min, v_max] as multiples of its bound: returns of either sign,
#: mostly positive (locomotion rewards) or mostly negative (costs)
SUPPORTS = {"symmetric": (-1.0, 1.0), "positive": (-0.1, 1.0), "negative": (-1.0, 0.1)}
#: Network sizes the sampler chooses from (actor, critic)
NET_ARCHS = {
    "small": {"pi": [64, 64], "qf": [256, 256]},
    "medium": {"pi": [256, 256], "qf": [512, 512, 256]},
    "paper": {"pi": [512, 256, 128], "qf": [1024, 512, 256]},
}


def sample_fasttd3_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sample FastTD3 hyperparameters: learning rate, batch size, gradient steps, n-step returns,
    exploration noise range, value support, discount and network size.

    :param trial: The Optuna trial
    :param n_actions: Action dimension (unused: the exploration noise is per env, not per action)
    :param n_envs: Number of envs (the batch is at least one sample per env)
    :param additional_args: Unused (HER is not supported)
    :return: FastTD3 constructor arguments
    """
    params = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 8, 14),
        "gradient_steps": trial.suggest_int("gradient_steps", 1, 8),
        "n_steps": trial.suggest_categorical("n_steps", [1, 3, 5]),
        "std_min": trial.suggest_float("std_min", 0.001, 0.2, log=True),
        "std_range": trial.suggest_float("std_range", 0.1, 0.8),
        "v_bound_log10": trial.suggest_float("v_bound_log10", 1.0, 4.0),
        "support": trial.suggest_categorical("support", list(SUPPORTS)),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 0.001, 0.05, log=True),
        "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
    }
    hyperparams = convert_fasttd3_params(params)
    # A batch smaller than the number of envs is refused by FastTD3
    hyperparams["batch_size"] = max(hyperparams["batch_size"], n_envs)
    for key in ("batch_size", "gamma", "std_max", "v_min", "v_max"):
        trial.set_user_attr(key, hyperparams[key])
    return hyperparams


def convert_fasttd3_params(params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn sampled (or stored) Optuna parameters into FastTD3 arguments.

    The support is ``SUPPORTS[support]`` scaled by ``10 ** v_bound_log10``; ``std_max = std_min + std_range``.
    """
    bound = round(10 ** params["v_bound_log10"], 1)
    low, high = SUPPORTS[params["support"]]
    return {
        "learning_rate": params["learning_rate"],
        "batch_size": 2 ** params["batch_size_pow"],
        "gradient_steps": params["gradient_steps"],
        "n_steps": params["n_steps"],
        "std_min": params["std_min"],
        "std_max": params["std_min"] + params["std_range"],
        "v_min": low * bound,
        "v_max": high * bound,
        "gamma": 1.0 - params["one_minus_gamma"],
        "policy_kwargs": {"net_arch": NET_ARCHS[params["net_arch"]]},
    }
