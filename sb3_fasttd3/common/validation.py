"""Checks of the algorithms' arguments, made before any env is created or memory allocated."""

import inspect
import numbers
from typing import Any

from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space

from sb3_fasttd3.common.acceleration import AMP_CHOICES, COMPILE_MODES
from sb3_fasttd3.common.buffers import DeviceReplayBuffer, check_timeout_handling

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


def check_off_policy_arguments(
    checker: ArgumentChecker,
    buffer_size: int | None,
    learning_starts: int | None,
    batch_size: int,
    tau: float,
    gamma: float,
    gradient_steps: int,
    n_steps: int,
    num_atoms: int,
    v_min: float,
    v_max: float,
    amp: bool | str,
    compile: bool | str,
) -> None:
    """Record the problems of the arguments FastTD3 and FastSAC share."""
    if buffer_size is not None:
        checker.number("buffer_size", buffer_size, 1, integer=True)
    if learning_starts is not None:
        checker.number("learning_starts", learning_starts, 0, integer=True)
    checker.number("batch_size", batch_size, 1, integer=True)
    checker.number("tau", tau, 0.0, 1.0)
    checker.number("gamma", gamma, 0.0, 1.0, low_open=True)
    checker.number("gradient_steps", gradient_steps, -1, integer=True)
    checker.number("n_steps", n_steps, 1, integer=True)
    checker.number("num_atoms", num_atoms, 2, integer=True)
    checker.number("v_min", v_min)
    checker.number("v_max", v_max)
    if isinstance(v_min, numbers.Real) and isinstance(v_max, numbers.Real):
        checker.require(v_min < v_max, f"v_min must be smaller than v_max (got v_min={v_min}, v_max={v_max})")
    checker.choice("amp", amp, AMP_CHOICES)
    checker.choice("compile", compile, (True, False, *COMPILE_MODES))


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
