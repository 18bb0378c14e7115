"""Mixed precision and ``torch.compile`` with an eager fallback."""

import contextlib
import functools
import threading
import time
import types
import warnings
from collections.abc import Callable
from typing import Any

import torch as th

#: Values accepted by ``amp=``
AMP_CHOICES = (True, False, "auto")
#: Modes accepted by ``compile=`` besides ``True`` (``"default"``) and ``False``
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
    return bool(amp)


def resolve_compile_mode(compile: bool | str) -> str | None:
    """:return: The ``torch.compile`` mode of a ``compile=`` value, or None to run eagerly."""
    if compile is False or compile is None:
        return None
    return "default" if compile is True else compile


def autocast(device: th.device, enabled: bool) -> contextlib.AbstractContextManager:
    """bf16 autocast on ``device`` when ``enabled`` (a no-op context otherwise)."""
    if not enabled:
        return contextlib.nullcontext()
    return th.autocast(device_type=device.type, dtype=th.bfloat16)


def _with_own_code(function: Callable) -> Callable:
    """
    ``function`` (a function or bound method) with a code object of its own. Dynamo keeps compiled
    code, and the recompile budget past which it silently runs a function eagerly, per code object:
    without a copy, all models of a process would share one budget for their losses.
    """
    if isinstance(function, types.MethodType):
        return types.MethodType(_with_own_code(function.__func__), function.__self__)
    if not isinstance(function, types.FunctionType):
        return function
    copy = types.FunctionType(
        function.__code__.replace(), function.__globals__, function.__name__, function.__defaults__, function.__closure__
    )
    copy.__kwdefaults__ = function.__kwdefaults__
    copy.__qualname__ = function.__qualname__
    return copy


def _backward_compiled_with_forward() -> contextlib.AbstractContextManager:
    """
    Compile a graph's backward together with its forward instead of at its first backward call, so
    that every compilation error surfaces inside the compiled call (where it is caught) and not in
    ``loss.backward()``.
    """
    # Imported here: ``torch._functorch.config`` is loaded by torch.compile's first use, not by ``import torch``
    from torch._functorch import config

    if "force_non_lazy_backward_lowering" not in getattr(config, "_config", {}):  # pragma: no cover - older torch
        return contextlib.nullcontext()
    return config.patch(force_non_lazy_backward_lowering=True)


class CompiledFunction:
    """
    A function run through ``torch.compile``, with an eager fallback.

    Compilation happens at the first call (and at recompilations). If a compiled call fails, a
    warning names the function and the error, and the function runs eagerly from then on (the
    failed call included): the functions compiled here compute losses and actions without side
    effects, so the eager rerun gives the call's result. A slow first compilation is never silent:
    a warning is issued if it has not finished after ``slow_compile_warning_s`` seconds, and the
    duration of the first call is kept in ``first_call_seconds``.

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
        self._compiled = None if mode is None else th.compile(_with_own_code(function), mode=mode)

    @property
    def is_compiled(self) -> bool:
        return self._compiled is not None

    def disable(self) -> None:
        """Run eagerly from now on."""
        self._compiled = None

    def __call__(self, *args: Any) -> Any:
        if self._compiled is None:
            return self.function(*args)
        try:
            with _backward_compiled_with_forward():
                if self.first_call_seconds is not None:
                    return self._compiled(*args)
                return self._first_call(*args)
        except Exception as error:
            warnings.warn(
                f"torch.compile of {self.name} failed ({type(error).__name__}: {error}); it runs without compiling "
                "from now on (pass compile=False to skip compilation)"
            )
            self.disable()
            return self.function(*args)

    def _first_call(self, *args: Any) -> Any:
        """Compile and run, reporting a compilation that takes long instead of stalling silently."""
        timer = threading.Timer(
            self.slow_compile_warning_s,
            warnings.warn,
            args=(f"torch.compile of {self.name} is still running after {self.slow_compile_warning_s:.0f} s",),
        )
        timer.daemon = True
        timer.start()
        start = time.perf_counter()
        try:
            return self._compiled(*args)  # type: ignore[misc]
        finally:
            timer.cancel()
            self.first_call_seconds = time.perf_counter() - start
