"""Checks of the algorithms' arguments, made before any env is created or memory allocated."""

import numbers
from typing import Any

from sb3_fasttd3.common.acceleration import AMP_CHOICES, COMPILE_MODES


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
