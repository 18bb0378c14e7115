"""Small helpers shared by the algorithms."""

import contextlib
import ctypes
import math
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.utils import FloatSchedule
from torch import nn

from sb3_fasttd3.common.type_aliases import TensorObs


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


#: The ``policy_kwargs`` keys the algorithm reads (the learning rates), not passed on to the policy
LEARNING_RATE_KWARGS = ("learning_rate_end", "actor_learning_rate")


def learning_rate_schedule(learning_rate: float | Callable[[float], float], learning_rate_end: float | None) -> Any:
    """
    :return: The SB3 schedule of ``learning_rate``, or a cosine decay from it to ``learning_rate_end`` when given
    :raises ValueError: For a ``learning_rate_end`` with a schedule as ``learning_rate``
    """
    if learning_rate_end is None:
        return FloatSchedule(learning_rate)
    if callable(learning_rate):
        raise ValueError("policy_kwargs['learning_rate_end'] needs a float learning_rate, not a schedule")
    return CosineSchedule(learning_rate, learning_rate_end)


def to_device(obs: np.ndarray | th.Tensor | dict[str, Any], device: th.device, dtype: th.dtype = th.float32) -> TensorObs:
    """
    :param obs: Observations: numpy arrays or tensors, or a dict of them
    :param device: Where the result lives
    :param dtype: Its dtype
    :return: The observations as tensors of ``dtype`` on ``device`` (no copy where they already are)
    """
    if isinstance(obs, dict):
        return {key: th.as_tensor(value, dtype=dtype, device=device) for key, value in obs.items()}
    return th.as_tensor(obs, dtype=dtype, device=device)


def weighted_mean(values: th.Tensor, weights: th.Tensor) -> th.Tensor:
    """:return: The mean of ``values`` weighted by ``weights`` (0 for samples to ignore), over the batch."""
    return (values * weights).sum() / weights.sum().clamp(min=1.0)


@contextlib.contextmanager
def frozen(parameters: list[nn.Parameter]) -> Iterator[None]:
    """
    Within the block, ``parameters`` need no gradient: a loss can be differentiated through their
    module without computing their gradients (the actor loss through the critic).
    """
    for parameter in parameters:
        parameter.requires_grad_(False)
    try:
        yield
    finally:
        for parameter in parameters:
            parameter.requires_grad_(True)


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """
    Within the block, a Ctrl-C (SIGINT) is held back and raised as ``KeyboardInterrupt`` when the
    block ends, so that a step of training is never left half-done (e.g. a transition stored but
    not counted). Only in the main thread, and only while Python's default SIGINT handler is installed.
    """
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    received: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if received:
        raise KeyboardInterrupt


class DeviceMeans:
    """
    Means of named training statistics, accumulated on the device without a host
    synchronisation and read once per log dump.
    """

    def __init__(self) -> None:
        self._sums: dict[str, th.Tensor] = {}
        self._weights: dict[str, th.Tensor | int] = {}
        self._counts: dict[str, int] = {}

    def add(self, **values: th.Tensor) -> None:
        """Add one value (a 0-d tensor) to each named statistic."""
        for name, value in values.items():
            self.add_weighted(name, value, 1)

    def add_weighted(self, name: str, total: th.Tensor, weight: th.Tensor | int) -> None:
        """
        Add a sum of ``weight`` values (0-d tensors, e.g. over the episodes that ended at a step) to ``name``,
        whose mean is then its total over its total weight (omitted while that weight is 0).
        """
        total = total.detach()
        self._sums[name] = self._sums[name] + total if name in self._sums else total.clone()
        self._weights[name] = self._weights.get(name, 0) + weight
        self._counts[name] = self._counts.get(name, 0) + 1

    def count(self, name: str) -> int:
        """:return: How many values ``name`` has had added since the last :meth:`pop`."""
        return self._counts.get(name, 0)

    def means(self) -> dict[str, float]:
        """:return: The mean of every statistic since the last :meth:`pop` (one host transfer)."""
        names = list(self._sums)
        if not names:
            return {}
        device = self._sums[names[0]].device
        sums = th.stack([self._sums[name].float() for name in names])
        weights = th.stack([th.as_tensor(self._weights[name], dtype=th.float32, device=device) for name in names])
        sums_and_weights = th.stack([sums, weights]).tolist()
        return {name: total / weight for name, total, weight in zip(names, *sums_and_weights) if weight > 0}

    def pop(self) -> dict[str, float]:
        """:return: The means since the last call, then starts anew."""
        means = self.means()
        self._sums.clear()
        self._weights.clear()
        self._counts.clear()
        return means


class _MallInfo2(ctypes.Structure):
    """glibc's ``struct mallinfo2``."""

    _fields_ = [
        (name, ctypes.c_size_t)
        for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")
    ]


def malloc_in_use() -> int | None:
    """
    :return: The bytes the C allocator (glibc's malloc) has handed out and not had back, or None without glibc 2.33+.
        A leak in native code (an autograd graph that keeps growing, say) shows here at once, where the process's
        RSS also moves with fragmentation and freed pages kept for reuse.
    """
    try:
        mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    mallinfo2.restype = _MallInfo2
    info = mallinfo2()
    return info.uordblks + info.hblkhd
