"""
Fused Linear+ReLU layers for CPUs: one oneDNN matmul with the bias and the ReLU fused into it.

The kernel is PyTorch's private ``torch.ops.mkldnn._linear_pointwise``, which may change or vanish
in any release. It is therefore used only where it was found to work: :func:`fused_dtypes` checks
it numerically against the plain layers at its first use in a process (forward and gradients,
per dtype) and answers "none" when the operator is missing or wrong, so the networks silently run
their plain layers instead. The networks choose with one switch, the policy argument
``fuse_linear_relu`` (see :func:`fused_dtypes`); ``benchmarks/README.md`` has the measurements
behind its default.
"""

import functools
import itertools
from typing import Any

import torch as th
from torch import nn
from torch.nn import functional as F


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


#: The kernels as custom operators, for compiled code (registered with the first successful check):
#: inductor cannot lower the fused kernel in training graphs, and its own graphs for these layers'
#: backward were measured slower than eager
_OPERATORS: dict[str, Any] = {}


def _register_operators() -> None:
    if _OPERATORS:
        return
    forward = th.library.custom_op("sb3_fasttd3::linear_relu", _linear_relu, mutates_args=())
    backward = th.library.custom_op("sb3_fasttd3::linear_relu_backward", _linear_relu_backward, mutates_args=())
    # Their fake (shape) implementations are the functions themselves: every op they call has one
    forward.register_fake(_linear_relu)
    backward.register_fake(_linear_relu_backward)
    _OPERATORS.update(forward=forward, backward=backward)


class _LinearReLU(th.autograd.Function):
    """
    ``relu(cat(inputs, dim=1) @ weight.T + bias)`` as one fused kernel; the backward is the usual
    one, except that only the input blocks that need a gradient get one. Compiled code calls the
    kernels through their custom operators, eager code directly (an operator's dispatch costs
    about 30 us a call).
    """

    @staticmethod
    def forward(ctx: Any, weight: th.Tensor, bias: th.Tensor, *inputs: th.Tensor) -> th.Tensor:
        x = inputs[0] if len(inputs) == 1 else th.cat(inputs, dim=1)
        output = (_OPERATORS["forward"] if th.compiler.is_compiling() else _linear_relu)(x, weight, bias)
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
        backward = _OPERATORS["backward"] if th.compiler.is_compiling() else _linear_relu_backward
        grad_x, grad_weight, grad_bias = backward(grad_output, x, weight, output, start, stop, weight_grad)
        input_grads = [
            grad_x[:, bounds[i] - start : bounds[i + 1] - start] if i in needed else None for i in range(len(bounds) - 1)
        ]
        if not weight_grad:
            return None, None, *input_grads
        return grad_weight, grad_bias, *input_grads


def _fused_layer(x: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:
    return _LinearReLU.apply(weight, bias, x)


@functools.cache
def kernel_works(dtype: th.dtype) -> bool:
    """
    :return: Whether the fused kernel exists in this torch build and gives the plain layers' output
        and gradients in ``dtype`` on a small random case (checked once per process and dtype)
    """
    if not (th.backends.mkldnn.is_available() and hasattr(th.ops.mkldnn, "_linear_pointwise")):
        return False
    try:
        _register_operators()
        generator = th.Generator().manual_seed(0)
        x, weight, bias = (th.randn(*shape, generator=generator) for shape in ((64, 24), (16, 24), (16,)))
        tolerance = dict(rtol=1e-4, atol=1e-4) if dtype == th.float32 else dict(rtol=3e-2, atol=3e-2)
        results = []
        for layer in (_fused_layer, lambda x, w, b: F.relu(F.linear(x, w, b))):
            inputs = [tensor.to(dtype).requires_grad_() for tensor in (x, weight, bias)]
            output = layer(*inputs)
            output.float().square().sum().backward()
            results.append([output.float(), *(tensor.grad.float() for tensor in inputs)])  # type: ignore[union-attr]
        return all(th.allclose(fused, plain, **tolerance) for fused, plain in zip(*results))
    except Exception:  # the operator is missing or changed: the plain layers are used
        return False


def fused_dtypes(fuse_linear_relu: bool | None) -> frozenset[th.dtype]:
    """
    The dtypes in which :func:`mlp_forward` fuses Linear+ReLU layers on CPU.

    :param fuse_linear_relu: ``None``: where the update benchmark showed a gain, under bf16 autocast;
        ``True``: also in float32 (measured neutral, an ablation); ``False``: never
    :return: Those of the dtypes asked for in which the kernel works (see :func:`kernel_works`)
    """
    if fuse_linear_relu is False:
        return frozenset()
    wanted = (th.bfloat16,) if fuse_linear_relu is None else (th.bfloat16, th.float32)
    return frozenset(dtype for dtype in wanted if kernel_works(dtype))


def mlp_forward(layers: nn.Sequential, *inputs: th.Tensor, fused: frozenset[th.dtype] = frozenset()) -> th.Tensor:
    """
    ``layers(th.cat(inputs, dim=1))``, except on CPU when the computation dtype (bf16 under bf16
    autocast, else the inputs' dtype) is in ``fused``: then every ``Linear`` followed by a ``ReLU``
    runs as one fused kernel, eagerly and compiled. The activations are written once instead of
    three times (matmul, bias, ReLU), and the first fused layer concatenates the inputs itself and
    computes input gradients only for the blocks that need them. The results and gradients are
    those of the plain layers up to rounding (tested).

    :param layers: An MLP such as SB3's ``create_mlp`` builds
    :param inputs: Input feature blocks, ``[batch, features_i]`` each
    :param fused: Dtypes in which to fuse (see :func:`fused_dtypes`)
    """
    x = inputs[0]
    if th.is_autocast_enabled("cpu"):
        dtype = th.bfloat16 if th.get_autocast_dtype("cpu") == th.bfloat16 else None
    else:
        dtype = x.dtype
    modules = list(layers)
    if dtype not in fused or x.device.type != "cpu" or x.dim() != 2 or not _fusable(modules, 0):
        return layers(x if len(inputs) == 1 else th.cat(inputs, dim=1))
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
    if i + 1 >= len(modules):
        return False
    module = modules[i]
    return isinstance(module, nn.Linear) and module.bias is not None and type(modules[i + 1]) is nn.ReLU
