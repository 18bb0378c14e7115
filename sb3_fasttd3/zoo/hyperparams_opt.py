"""Optuna search spaces of FastTD3 and FastSAC for ``python -m rl_zoo3.train --algo fasttd3|fastsac -optimize``."""

from typing import Any

import optuna

#: Shapes of the value support [v_min, v_max] as multiples of its bound, which studies made before the support fitted
#: itself sampled (their stored trials still convert): returns of either sign, mostly positive or mostly negative
SUPPORTS = {"symmetric": (-1.0, 1.0), "positive": (-0.1, 1.0), "negative": (-1.0, 0.1)}
#: Network sizes the sampler chooses from (actor, critic)
NET_ARCHS = {
    "small": {"pi": [64, 64], "qf": [256, 256]},
    "medium": {"pi": [256, 256], "qf": [512, 512, 256]},
    "paper": {"pi": [512, 256, 128], "qf": [1024, 512, 256]},
}


def _sample_shared_params(trial: optuna.Trial) -> dict[str, Any]:
    """
    The search space both algorithms share: optimisation, n-step returns, discount, networks. Not the value support:
    the default one fits itself to the rewards seen (``v_min="auto"``, ``v_max="auto"``).
    """
    return {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 8, 14),
        "gradient_steps": trial.suggest_int("gradient_steps", 1, 8),
        "n_steps": trial.suggest_categorical("n_steps", [1, 3, 5]),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 0.001, 0.05, log=True),
        "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
    }


def _convert_shared_params(params: dict[str, Any]) -> dict[str, Any]:
    """The shared arguments; a trial of an earlier study that sampled the support gets ``SUPPORTS[support]`` scaled
    by ``10 ** v_bound_log10``, new trials the fitted default."""
    converted = {
        "learning_rate": params["learning_rate"],
        "batch_size": 2 ** params["batch_size_pow"],
        "gradient_steps": params["gradient_steps"],
        "n_steps": params["n_steps"],
        "gamma": 1.0 - params["one_minus_gamma"],
        "policy_kwargs": {"net_arch": NET_ARCHS[params["net_arch"]]},
    }
    if "v_bound_log10" in params:
        bound = round(10 ** params["v_bound_log10"], 1)
        low, high = SUPPORTS[params["support"]]
        converted.update(v_min=low * bound, v_max=high * bound)
    return converted


def _sampled(trial: optuna.Trial, params: dict[str, Any], convert, n_envs: int) -> dict[str, Any]:
    hyperparams = convert(params)
    # A batch smaller than the number of envs is refused
    hyperparams["batch_size"] = max(hyperparams["batch_size"], n_envs)
    for key in ("batch_size", "gamma"):
        trial.set_user_attr(key, hyperparams[key])
    return hyperparams


def convert_fasttd3_params(params: dict[str, Any]) -> dict[str, Any]:
    """Sampled (or stored) Optuna parameters as FastTD3 arguments; ``std_max = std_min + std_range``."""
    return {
        **_convert_shared_params(params),
        "std_min": params["std_min"],
        "std_max": params["std_min"] + params["std_range"],
    }


def sample_fasttd3_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sample FastTD3 hyperparameters: learning rate, batch size, gradient steps, n-step returns,
    exploration noise range, discount and network size.

    :param trial: The Optuna trial
    :param n_actions: Action dimension (unused: the exploration noise is per env, not per action)
    :param n_envs: Number of envs (the batch is at least one sample per env)
    :param additional_args: Unused (HER is not supported)
    :return: FastTD3 constructor arguments
    """
    params = _sample_shared_params(trial)
    params["std_min"] = trial.suggest_float("std_min", 0.001, 0.2, log=True)
    params["std_range"] = trial.suggest_float("std_range", 0.1, 0.8)
    return _sampled(trial, params, convert_fasttd3_params, n_envs)


def convert_fastsac_params(params: dict[str, Any]) -> dict[str, Any]:
    """Sampled (or stored) Optuna parameters as FastSAC arguments; the temperature starts at ``ent_coef_init``."""
    return {**_convert_shared_params(params), "ent_coef": f"auto_{params['ent_coef_init']:.3g}"}


def sample_fastsac_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sample FastSAC hyperparameters: those FastTD3 shares (learning rate, batch size, gradient steps,
    n-step returns, discount, network size) and the temperature's initial value.

    :param trial: The Optuna trial
    :param n_actions: Action dimension (unused: the target entropy is -n_actions)
    :param n_envs: Number of envs (the batch is at least one sample per env)
    :param additional_args: Unused (HER is not supported)
    :return: FastSAC constructor arguments
    """
    params = _sample_shared_params(trial)
    params["ent_coef_init"] = trial.suggest_float("ent_coef_init", 1e-4, 1e-1, log=True)
    return _sampled(trial, params, convert_fastsac_params, n_envs)


#: The sampler and the converter of each ``--algo``
SAMPLERS = {"fasttd3": sample_fasttd3_params, "fastsac": sample_fastsac_params}
CONVERTERS = {"fasttd3": convert_fasttd3_params, "fastsac": convert_fastsac_params}
