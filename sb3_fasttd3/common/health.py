"""Numerical faults during training, watched on the device and read at check time (no host sync per step)."""

import torch as th
from torch import nn

#: Updates between two reads of the device-side record (besides every log dump and the end of ``learn``)
CHECK_INTERVAL = 1000
#: Share of the critic targets' mass clipped at one end of the support (mean since the last log dump)
#: beyond which training stops with ``strict_support=True``: the support is far too small for the task's returns
SUPPORT_CLIPPED_LIMIT = 0.9
#: Share of the critic targets' mass clipped at the support's ends over a logging window beyond which
#: training warns (once per model)
SUPPORT_CLIPPED_WARNING = 0.1


class TrainingDivergedError(RuntimeError):
    """Training produced non-finite values, or targets far outside the critic's support; the message says which."""


class TrainingHealth:
    """
    Records, on the device, the first update at which each watched value (the losses) was NaN or
    infinite. :meth:`first_non_finite` reads the record (one host transfer).

    :param device: Where the record lives
    """

    def __init__(self, device: th.device):
        self.device = device
        self._first_non_finite: dict[str, th.Tensor] = {}

    def record(self, update: int, **values: th.Tensor) -> None:
        """Note ``update`` for each 0-d value that is not finite, unless an earlier update was noted."""
        for name, value in values.items():
            first = self._first_non_finite.get(name)
            if first is None:
                first = self._first_non_finite[name] = th.full((), -1, dtype=th.long, device=self.device)
            bad = ~th.isfinite(value.detach()) & (first < 0)
            self._first_non_finite[name] = th.where(bad, update, first)

    def first_non_finite(self) -> dict[str, int]:
        """:return: For each value that went non-finite, the first update at which it did."""
        if not self._first_non_finite:
            return {}
        names = list(self._first_non_finite)
        firsts = th.stack([self._first_non_finite[name] for name in names]).tolist()
        return {name: first for name, first in zip(names, firsts) if first >= 0}


def non_finite_parameters(modules: dict[str, nn.Module]) -> str | None:
    """
    :return: Which parameters and buffers of ``modules`` hold NaN or infinite values, in words (the first
        two of each module and their count), or None if none does
    """
    parts = []
    for prefix, module in modules.items():
        names = [
            f"{prefix}.{name}"
            for name, tensor in [*module.named_parameters(), *module.named_buffers()]
            if tensor.is_floating_point() and not bool(th.isfinite(tensor).all())
        ]
        if names:
            parts.append(", ".join(names[:2]) + (f" and {len(names) - 2} more" if len(names) > 2 else ""))
    return "; ".join(parts) or None
