"""Small helpers shared by the algorithms."""

import math


class CosineSchedule:
    """
    Cosine decay of the learning rate from ``initial_value`` to ``final_value`` over training,
    as an SB3 ``Schedule`` (a function of the progress remaining, 1 at the start and 0 at the end).

    :param initial_value: Value at the start of training
    :param final_value: Value at the end of training
    """

    def __init__(self, initial_value: float, final_value: float):
        self.initial_value = float(initial_value)
        self.final_value = float(final_value)

    def __call__(self, progress_remaining: float) -> float:
        progress_done = min(max(1.0 - progress_remaining, 0.0), 1.0)
        cosine = 0.5 * (1.0 + math.cos(math.pi * progress_done))
        return self.final_value + (self.initial_value - self.final_value) * cosine

    def __repr__(self) -> str:
        return f"CosineSchedule({self.initial_value}, {self.final_value})"
