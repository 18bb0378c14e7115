"""Mixed precision and ``torch.compile`` with an eager fallback."""

import contextlib
import functools
import itertools
import threading
import time
import types
import warnings
from collections.abc import Callable
from typing import Any

import torch as th
from torch import nn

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


def _with_own_code(function: Callable) -> Callable:
    """
    ``function`` (a function or bound method) with a code object of its own. Dynamo keeps compiled
    code, and the recompile budget past which it silently runs a function eagerly, per code object:
    without a copy, all FastTD3 models of a process would share one budget for their losses.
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


def _linear_relu(x: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:
    return th.ops.mkldnn._linear_pointwise(x, weight, bias, "relu", [], "")


def _linear_relu_backward(
    grad_output: th.Tensor,
    x: th.Tensor,
    weight: th.Tensor,
    output: th.Tensor,
    input_start: int,
    input_stop: int,
    weight_grad: bool,
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    :return: The gradients of the input columns ``input_start:input_stop`` (empty when the range
        is), of the weight and of the bias (empty unless ``weight_grad``)
    """
    grad = th.ops.aten.threshold_backward(grad_output, output, 0)
    # Only the columns asked for: the actor loss needs the critic's action columns, not its observation ones
    grad_x = grad @ weight[:, input_start:input_stop] if input_stop > input_start else grad.new_empty(0)
    if not weight_grad:
        return grad_x, grad.new_empty(0), grad.new_empty(0)
    return grad_x, grad.t() @ x, grad.sum(dim=0)


# The same kernels as operators of their own, for compiled code: inductor cannot lower the fused
# kernel in training graphs, and its own graphs for these layers' backward were measured slower than eager
_linear_relu_op = th.library.custom_op("sb3_fasttd3::linear_relu", _linear_relu, mutates_args=())
_linear_relu_backward_op = th.library.custom_op("sb3_fasttd3::linear_relu_backward", _linear_relu_backward, mutates_args=())


# Their fake (shape) implementations are the functions themselves: every op they call has one
_linear_relu_op.register_fake(_linear_relu)
_linear_relu_backward_op.register_fake(_linear_relu_backward)


class _LinearReLU(th.autograd.Function):
    """
    ``relu(cat(inputs, dim=1) @ weight.T + bias)`` as one oneDNN matmul with the bias and the ReLU
    fused into it; the backward is the usual one, except that only the input blocks that need a
    gradient get one. Compiled code calls the kernels through their custom operators, eager code
    directly (an operator's dispatch costs about 30 us a call).
    """

    @staticmethod
    def forward(ctx: Any, weight: th.Tensor, bias: th.Tensor, *inputs: th.Tensor) -> th.Tensor:
        x = inputs[0] if len(inputs) == 1 else th.cat(inputs, dim=1)
        output = (_linear_relu_op if th.compiler.is_compiling() else _linear_relu)(x, weight, bias)
        ctx.save_for_backward(x, weight, output)
        # Each block's first and last column + 1
        ctx.bounds = list(itertools.accumulate((part.shape[1] for part in inputs), initial=0))
        return output

    @staticmethod
    def backward(ctx: Any, grad_output: th.Tensor) -> tuple[th.Tensor | None, ...]:
        x, weight, output = ctx.saved_tensors
        weight_grad = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        bounds = ctx.bounds
        # The columns spanned by the input blocks that need a gradient
        needed = [i for i, needs_grad in enumerate(ctx.needs_input_grad[2:]) if needs_grad]
        start, stop = (bounds[needed[0]], bounds[needed[-1] + 1]) if needed else (0, 0)
        backward = _linear_relu_backward_op if th.compiler.is_compiling() else _linear_relu_backward
        grad_x, grad_weight, grad_bias = backward(grad_output, x, weight, output, start, stop, weight_grad)
        input_grads = [
            grad_x[:, bounds[i] - start : bounds[i + 1] - start] if i in needed else None for i in range(len(bounds) - 1)
        ]
        if not weight_grad:
            return None, None, *input_grads
        return grad_weight, grad_bias, *input_grads


#: Whether :func:`mlp_forward` fuses Linear+ReLU on CPU (set False to compare)
FUSE_LINEAR_RELU = True
#: Whether this build of torch has the fused oneDNN kernel (a constant: dynamo cannot trace the check)
HAS_FUSED_LINEAR_RELU = th.backends.mkldnn.is_available() and hasattr(th.ops.mkldnn, "_linear_pointwise")


def fused_linear_relu_dtype(x: th.Tensor) -> th.dtype | None:
    """
    :return: The dtype in which :func:`mlp_forward` runs fused Linear+ReLU kernels for the input
        ``x``: bf16 under bf16 autocast on CPU, float32 for a float32 input on CPU outside autocast,
        None (no fusion) otherwise
    """
    if not (FUSE_LINEAR_RELU and HAS_FUSED_LINEAR_RELU and x.device.type == "cpu" and x.dim() == 2):
        return None
    if th.is_autocast_enabled("cpu"):
        return th.bfloat16 if th.get_autocast_dtype("cpu") == th.bfloat16 else None
    return th.float32 if x.dtype == th.float32 else None


def mlp_forward(layers: nn.Sequential, *inputs: th.Tensor) -> th.Tensor:
    """
    ``layers(th.cat(inputs, dim=1))``, except on CPU, where every ``Linear`` followed by a ``ReLU``
    runs as one fused oneDNN kernel, eagerly and compiled: the activations are written once
    instead of three times (matmul, bias, ReLU), and compiled code calls the same kernels as eager
    code for these layers (inductor's own CPU training graphs for them were measured 10-15% slower,
    see ``benchmarks/README.md``). The first fused layer concatenates the inputs itself and
    computes input gradients only for the blocks that need them. The results and gradients are
    those of ``layers(th.cat(inputs, dim=1))`` (tested).

    :param layers: An MLP such as SB3's ``create_mlp`` builds
    :param inputs: Input feature blocks, ``[batch, features_i]`` each
    """
    dtype = fused_linear_relu_dtype(inputs[0])
    modules = list(layers)
    if dtype is None or not _fusable(modules, 0):
        return layers(inputs[0] if len(inputs) == 1 else th.cat(inputs, dim=1))
    x = _LinearReLU.apply(modules[0].weight.to(dtype), modules[0].bias.to(dtype), *(part.to(dtype) for part in inputs))
    i = 2
    while i < len(modules):
        if _fusable(modules, i):
            x = _LinearReLU.apply(modules[i].weight.to(dtype), modules[i].bias.to(dtype), x)
            i += 2
        else:
            x = modules[i](x)
            i += 1
    return x


def _fusable(modules: list[nn.Module], i: int) -> bool:
    """:return: Whether ``modules[i]`` is a ``Linear`` with a bias followed by a ``ReLU``."""
    module = modules[i]
    return (
        isinstance(module, nn.Linear) and module.bias is not None and i + 1 < len(modules) and type(modules[i + 1]) is nn.ReLU
    )
