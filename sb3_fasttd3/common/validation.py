"""Checks of the algorithms' arguments, made before any env is created or memory allocated."""

import inspect
import math
import numbers
import os
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_fasttd3.common.acceleration import AMP_CHOICES, COMPILE_MODES
from sb3_fasttd3.common.buffers import DeviceReplayBuffer, check_timeout_handling
from sb3_fasttd3.common.simba import NETWORKS
from sb3_fasttd3.common.utils import LEARNING_RATE_KWARGS

#: Observation spaces (or parts of a Dict space) the policies preprocess, as SB3 does
SUPPORTED_OBSERVATION_SPACES = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)
#: Replay buffer arguments the algorithms set from their own
BUFFER_ARGUMENTS_SET_BY_THE_ALGORITHM = (
    *("buffer_size", "observation_space", "action_space", "device", "n_envs", "n_steps", "gamma", "optimize_memory_usage"),
)


class UnsupportedSpaceError(AssertionError, ValueError):
    """
    An observation or action space the algorithms cannot train on. It is an ``AssertionError``, the
    type of SB3's own check of an algorithm's supported action spaces, and a ``ValueError``.
    """


class ArgumentChecker:
    """
    Collects what is wrong with an algorithm's arguments and reports it all in one ``ValueError``,
    each problem naming the argument, its value and what is allowed.

    :param algorithm: Name of the algorithm, for the message
    """

    def __init__(self, algorithm: str):
        self.algorithm = algorithm
        self.problems: list[str] = []

    def require(self, condition: bool, problem: str) -> None:
        """Record ``problem`` unless ``condition`` holds."""
        if not condition:
            self.problems.append(problem)

    def number(
        self,
        name: str,
        value: Any,
        low: float | None = None,
        high: float | None = None,
        *,
        low_open: bool = False,
        high_open: bool = False,
        integer: bool = False,
    ) -> None:
        """``value`` is a real number (an integer if ``integer``) in the given, possibly open, range."""
        kind = numbers.Integral if integer else numbers.Real
        allowed = "an integer" if integer else "a number"
        if low is not None and high is not None:
            allowed += f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        elif low is not None:
            allowed += f" {'>' if low_open else '>='} {low:g}"
        elif high is not None:
            allowed += f" {'<' if high_open else '<='} {high:g}"
        too_low = too_high = False
        valid_type = isinstance(value, kind) and not isinstance(value, bool) and value == value  # (NaN != NaN)
        if valid_type:
            too_low = low is not None and (value <= low if low_open else value < low)
            too_high = high is not None and (value >= high if high_open else value > high)
        if not valid_type or too_low or too_high:
            self.problems.append(f"{name} must be {allowed} (got {value!r})")

    def choice(self, name: str, value: Any, choices: tuple) -> None:
        """``value`` is one of ``choices`` (compared with ``is`` for booleans, so 1 is not True)."""
        valid = any(value is choice if isinstance(choice, bool) else (not isinstance(value, bool) and value == choice)
                    for choice in choices)  # fmt: skip
        self.require(valid, f"{name} must be one of {', '.join(map(repr, choices))} (got {value!r})")

    def raise_problems(self) -> None:
        """:raises ValueError: Listing every problem recorded, if any."""
        if self.problems:
            raise ValueError(f"Invalid {self.algorithm} arguments: " + "; ".join(self.problems))


def check_off_policy_arguments(checker: ArgumentChecker, algorithm: type, arguments: dict[str, Any]) -> None:
    """
    Record the problems of the arguments FastTD3 and FastSAC share.

    :param checker: Where the problems go
    :param algorithm: The algorithm class (for its policy aliases)
    :param arguments: The algorithm's constructor arguments by name (its ``locals()`` on entry)
    """
    check_policy(checker, algorithm, arguments["policy"], arguments["policy_kwargs"])
    learning_rate = arguments["learning_rate"]
    if not callable(learning_rate):
        checker.number("learning_rate", learning_rate, 0.0, low_open=True)
    for name, low in (("buffer_size", 1), ("learning_starts", 0)):
        if arguments[name] is not None:
            checker.number(name, arguments[name], low, integer=True)
    checker.number("batch_size", arguments["batch_size"], 1, integer=True)
    checker.number("tau", arguments["tau"], 0.0, 1.0)
    checker.number("gamma", arguments["gamma"], 0.0, 1.0, low_open=True)
    train_freq = arguments["train_freq"]
    if isinstance(train_freq, (tuple, list)):
        valid = (
            len(train_freq) == 2
            and isinstance(train_freq[0], numbers.Integral)
            and not isinstance(train_freq[0], bool)
            and train_freq[0] >= 1
            and train_freq[1] in ("step", "episode")
        )
        checker.require(
            valid, f"train_freq must be an integer >= 1 or (integer >= 1, 'step' or 'episode') (got {train_freq!r})"
        )
    else:
        checker.number("train_freq", train_freq, 1, integer=True)
    checker.number("gradient_steps", arguments["gradient_steps"], -1, integer=True)
    checker.number("n_steps", arguments["n_steps"], 1, integer=True)
    checker.number("num_atoms", arguments["num_atoms"], 2, integer=True)
    check_support(checker, arguments["v_min"], arguments["v_max"], arguments["policy_kwargs"])
    if arguments["max_grad_norm"] is not None:
        checker.number("max_grad_norm", arguments["max_grad_norm"], 0.0, low_open=True)
    for name in ("use_cdq", "strict_support", "normalize_obs", "normalize_reward", "optimize_memory_usage"):
        checker.choice(name, arguments[name], (True, False))
    checker.choice("amp", arguments["amp"], AMP_CHOICES)
    checker.choice("compile", arguments["compile"], (True, False, *COMPILE_MODES))
    checker.choice("distributed", arguments["distributed"], (True, False, "auto"))
    checker.number("stats_window_size", arguments["stats_window_size"], 1, integer=True)
    checker.number("verbose", arguments["verbose"], 0, integer=True)
    if arguments["seed"] is not None:
        checker.number("seed", arguments["seed"], 0, integer=True)
    tensorboard_log = arguments["tensorboard_log"]
    checker.require(
        tensorboard_log is None or isinstance(tensorboard_log, (str, os.PathLike)),
        f"tensorboard_log must be a folder path or None (got {tensorboard_log!r})",
    )
    action_noise = arguments["action_noise"]
    checker.require(
        action_noise is None or isinstance(action_noise, ActionNoise),
        f"action_noise must be an SB3 ActionNoise or None (got {action_noise!r})",
    )
    check_replay_buffer_arguments(checker, arguments["replay_buffer_class"], arguments["replay_buffer_kwargs"])
    check_policy_kwargs(checker, arguments["policy_kwargs"])


def check_support(checker: ArgumentChecker, v_min: Any, v_max: Any, policy_kwargs: dict[str, Any] | None) -> None:
    """Record the problems of the critics' support: both bounds ``"auto"`` (fitted), or two finite numbers in order."""
    fitted = [bound == "auto" for bound in (v_min, v_max)]
    if all(fitted):
        checker.require(
            not isinstance(policy_kwargs, dict) or policy_kwargs.get("critic_initial_value") is None,
            "policy_kwargs['critic_initial_value'] needs a fixed support (numbers for v_min and v_max): "
            "a fitted support (v_min='auto', v_max='auto') is only known once rewards are seen, and its critics "
            "start halfway between 0 and its top",
        )
        return
    if any(fitted):
        checker.problems.append(
            f"v_min and v_max must both be 'auto' (a support fitted to the rewards seen) or both be numbers "
            f"(got v_min={v_min!r}, v_max={v_max!r})"
        )
        return
    checker.number("v_min", v_min)
    checker.number("v_max", v_max)
    if isinstance(v_min, numbers.Real) and isinstance(v_max, numbers.Real):
        checker.require(
            math.isfinite(v_min) and math.isfinite(v_max), f"v_min and v_max must be finite (got {v_min}, {v_max})"
        )
        checker.require(v_min < v_max, f"v_min must be smaller than v_max (got v_min={v_min}, v_max={v_max})")


def check_policy_kwargs(checker: ArgumentChecker, policy_kwargs: dict[str, Any] | None) -> None:
    """Record the problems of the values of ``policy_kwargs`` (an unknown key is refused when the policy is chosen)."""
    if policy_kwargs is None:
        return
    if not isinstance(policy_kwargs, dict):
        checker.problems.append(f"policy_kwargs must be a dict or None (got {policy_kwargs!r})")
        return
    kwargs = policy_kwargs
    if "net_arch" in kwargs and kwargs["net_arch"] is not None:
        net_arch = kwargs["net_arch"]

        def sizes(value: Any) -> bool:
            return isinstance(value, (list, tuple)) and all(
                isinstance(size, numbers.Integral) and not isinstance(size, bool) and size >= 1 for size in value
            )

        valid = sizes(net_arch) or (
            isinstance(net_arch, dict) and set(net_arch) == {"pi", "qf"} and all(map(sizes, net_arch.values()))
        )
        checker.require(
            valid,
            "policy_kwargs['net_arch'] must be a list of layer sizes (integers >= 1) or dict(pi=[...], qf=[...]) "
            f"(got {net_arch!r})",
        )
    for key, base in (
        ("activation_fn", nn.Module),
        ("optimizer_class", th.optim.Optimizer),
        ("features_extractor_class", BaseFeaturesExtractor),
    ):
        if key in kwargs:
            value = kwargs[key]
            checker.require(
                isinstance(value, type) and issubclass(value, base),
                f"policy_kwargs['{key}'] must be a subclass of {base.__module__}.{base.__qualname__} (got {value!r})",
            )
    for key in ("optimizer_kwargs", "features_extractor_kwargs"):
        if key in kwargs and kwargs[key] is not None:
            checker.require(isinstance(kwargs[key], dict), f"policy_kwargs['{key}'] must be a dict (got {kwargs[key]!r})")
    if "n_critics" in kwargs:
        checker.number("policy_kwargs['n_critics']", kwargs["n_critics"], 1, integer=True)
    if "learning_rate_end" in kwargs:
        checker.number("policy_kwargs['learning_rate_end']", kwargs["learning_rate_end"], 0.0)
    if "actor_learning_rate" in kwargs:
        checker.number("policy_kwargs['actor_learning_rate']", kwargs["actor_learning_rate"], 0.0, low_open=True)
    if "fuse_linear_relu" in kwargs:
        checker.choice("policy_kwargs['fuse_linear_relu']", kwargs["fuse_linear_relu"], (True, False, None))
    for key in ("actor_keys", "critic_only_keys"):
        value = kwargs.get(key)
        valid = value is None or (isinstance(value, (list, tuple)) and all(isinstance(item, str) for item in value))
        checker.require(valid, f"policy_kwargs['{key}'] must be a list of observation keys (got {value!r})")
    for key in ("share_features_extractor", "normalize_images"):
        if key in kwargs:
            checker.choice(f"policy_kwargs['{key}']", kwargs[key], (True, False))
    if kwargs.get("network") is not None:
        checker.choice("policy_kwargs['network']", kwargs["network"], NETWORKS)
    simnorm = kwargs.get("simnorm")
    if simnorm is not None:
        groups = simnorm if isinstance(simnorm, dict) else {"pi": simnorm, "qf": simnorm}
        valid = set(groups) <= {"pi", "qf"} and all(
            isinstance(size, numbers.Integral) and not isinstance(size, bool) and size >= 1 for size in groups.values()
        )
        checker.require(
            valid, f"policy_kwargs['simnorm'] must be a group size (integer >= 1) or dict(pi=..., qf=...) (got {simnorm!r})"
        )


def check_policy(checker: ArgumentChecker, algorithm: type, policy: Any, policy_kwargs: dict[str, Any] | None) -> None:
    """Record a policy that is neither an alias of ``algorithm`` nor a class, and ``policy_kwargs`` it does not take."""
    aliases = sorted(algorithm.policy_aliases)
    if isinstance(policy, str):
        if policy not in algorithm.policy_aliases:
            checker.problems.append(f"policy must be one of {aliases} or a policy class (got {policy!r})")
            return
        policy = algorithm.policy_aliases[policy]
    if not isinstance(policy, type):
        checker.problems.append(f"policy must be one of {aliases} or a policy class (got {policy!r})")
        return
    if isinstance(policy_kwargs, dict):
        accepted = set(LEARNING_RATE_KWARGS)
        for cls in policy.__mro__:
            if "__init__" in vars(cls):
                accepted |= set(inspect.signature(cls.__init__).parameters)
        unknown = sorted(set(policy_kwargs) - accepted)
        checker.require(not unknown, f"policy_kwargs has keys {unknown} that {policy.__name__} does not take")


def check_replay_buffer_arguments(
    checker: ArgumentChecker, replay_buffer_class: type | None, replay_buffer_kwargs: dict[str, Any] | None
) -> None:
    """Record the problems of ``replay_buffer_class`` / ``replay_buffer_kwargs`` (SB3's meaning where it applies)."""
    buffer_class = DeviceReplayBuffer if replay_buffer_class is None else replay_buffer_class
    if not (isinstance(buffer_class, type) and issubclass(buffer_class, DeviceReplayBuffer)):
        checker.problems.append(
            f"replay_buffer_class must be DeviceReplayBuffer or a subclass of it, which keep the data on the training "
            f"device and compute n-step returns at sample time (got {replay_buffer_class!r})"
        )
        return
    kwargs = dict(replay_buffer_kwargs or {})
    reserved = sorted(set(kwargs) & set(BUFFER_ARGUMENTS_SET_BY_THE_ALGORITHM))
    checker.require(
        not reserved, f"replay_buffer_kwargs must not set {reserved}: the algorithm sets them from its own arguments"
    )
    accepted = inspect.signature(buffer_class.__init__).parameters
    unknown = sorted(key for key in kwargs if key not in accepted)
    checker.require(not unknown, f"replay_buffer_kwargs has arguments {unknown} that {buffer_class.__name__} does not take")
    try:
        check_timeout_handling(kwargs.get("handle_timeout_termination", True))
    except ValueError as error:
        checker.problems.append(f"replay_buffer_kwargs: {error}")


def check_spaces(algorithm: str, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """
    :raises UnsupportedSpaceError: For a non-Box action space, image observations, or observation
        parts that SB3's preprocessing does not cover
    """
    if not isinstance(action_space, spaces.Box):
        raise UnsupportedSpaceError(f"{algorithm} needs a continuous (Box) action space, got {action_space}")
    parts = observation_space.spaces if isinstance(observation_space, spaces.Dict) else {"observation": observation_space}
    for key, space in parts.items():
        if is_image_space(space, check_channels=False):
            raise UnsupportedSpaceError(
                f"Image observations are not supported yet by {algorithm} ({key!r}: {space}); "
                "use flat observations, e.g. features from a pre-trained encoder"
            )
        if not isinstance(space, SUPPORTED_OBSERVATION_SPACES):
            raise UnsupportedSpaceError(
                f"{algorithm} takes Box, Discrete, MultiDiscrete and MultiBinary observations (or a Dict of them), "
                f"got {key!r}: {space}; flatten it first, e.g. with gymnasium.wrappers.FlattenObservation"
            )
