"""Mixed precision and ``torch.compile`` with an eager fallback."""

import contextlib
import functools
import threading
import time
import warnings
from collections.abc import Callable
from typing import Any

import torch as th

#: Modes accepted by ``compile=`` (``True`` means ``"default"``)
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


@functools.cache
def cpu_has_bf16_matmul() -> bool:
    """:return: Whether this CPU has bf16 matrix instructions (AMX or AVX512-BF16), where bf16 matmuls beat fp32."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            flags = set(cpuinfo.read().split())
    except OSError:
        return False
    return bool({"amx_bf16", "avx512_bf16"} & flags)


def resolve_amp(amp: bool | str, device: th.device) -> bool:
    """
    :param amp: ``True`` (bf16 autocast), ``False`` (fp32) or ``"auto"``: bf16 on CUDA devices that
        support it and on CPUs with bf16 matrix units, fp32 elsewhere
    :param device: Training device
    :return: Whether to train under bf16 autocast
    """
    if amp == "auto":
        if device.type == "cuda":
            return th.cuda.is_bf16_supported()
        return device.type == "cpu" and cpu_has_bf16_matmul()
    if not isinstance(amp, bool):
        raise ValueError(f"amp must be True, False or 'auto', got {amp!r}")
    return amp


def resolve_compile_mode(compile: bool | str) -> str | None:
    """:return: The ``torch.compile`` mode, or None to run eagerly."""
    if compile is False or compile is None:
        return None
    if compile is True:
        return "default"
    if compile not in COMPILE_MODES:
        raise ValueError(f"compile must be a bool or one of {COMPILE_MODES}, got {compile!r}")
    return compile


def autocast(device: th.device, enabled: bool) -> contextlib.AbstractContextManager:
    """bf16 autocast on ``device`` when ``enabled`` (a no-op context otherwise)."""
    if not enabled:
        return contextlib.nullcontext()
    return th.autocast(device_type=device.type, dtype=th.bfloat16)


class CompiledFunction:
    """
    A function run through ``torch.compile``, which can be switched back to eager execution.

    Compilation happens at the first call. A slow first compilation is never silent: a warning
    is issued if it has not finished after ``slow_compile_warning_s`` seconds, and the duration
    of the first call is kept in ``first_call_seconds``. The caller decides what to do when a
    compiled call fails (FastTD3 warns once and calls :meth:`disable` on all its functions).

    :param function: The eager function
    :param mode: ``torch.compile`` mode, or None to run eagerly
    :param name: Name used in warnings
    :param slow_compile_warning_s: Seconds after which a still-running first compilation is reported
    """

    def __init__(self, function: Callable, mode: str | None, name: str, slow_compile_warning_s: float = 120.0):
        self.function = function
        self.name = name
        self.slow_compile_warning_s = slow_compile_warning_s
        self.first_call_seconds: float | None = None
        self._compiled = None if mode is None else th.compile(function, mode=mode)

    @property
    def is_compiled(self) -> bool:
        return self._compiled is not None

    def disable(self) -> None:
        """Run eagerly from now on."""
        self._compiled = None

    def __call__(self, *args: Any) -> Any:
        if self._compiled is None:
            return self.function(*args)
        if self.first_call_seconds is not None:
            return self._compiled(*args)
        # First call: compiles. Report it if it takes long instead of stalling silently
        timer = threading.Timer(
            self.slow_compile_warning_s,
            warnings.warn,
            args=(f"torch.compile of {self.name} is still running after {self.slow_compile_warning_s:.0f} s",),
        )
        timer.daemon = True
        timer.start()
        start = time.perf_counter()
        try:
            return self._compiled(*args)
        finally:
            timer.cancel()
            self.first_call_seconds = time.perf_counter() - start
