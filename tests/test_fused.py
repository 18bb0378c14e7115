"""The fused Linear+ReLU CPU kernels: same results as the plain layers, one switch, a self-check with a fallback."""

import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common import fused
from sb3_fasttd3.common.acceleration import autocast
from sb3_fasttd3.common.fused import fused_dtypes, kernel_works, mlp_forward

needs_kernel = pytest.mark.skipif(not kernel_works(th.float32), reason="this torch build has no working fused kernel")
#: bf16, where the CPU's oneDNN has a bf16 kernel: on an AVX2-only CPU (no AVX512-BF16 or AMX) it cannot create the
#: fused primitive, the self-check says so, and the plain layers run (fused_dtypes(None) is then empty)
BFLOAT16 = pytest.param(
    th.bfloat16,
    marks=pytest.mark.skipif(not kernel_works(th.bfloat16), reason="no fused bf16 kernel on this CPU (oneDNN, AVX2 only)"),
)


@needs_kernel
@pytest.mark.parametrize("squash_output", [False, True])
@pytest.mark.parametrize("dtype", [th.float32, BFLOAT16])
@pytest.mark.parametrize("input_grads", [(), (0,), (1,), (0, 1)])
def test_fused_layers_match_the_plain_layers(squash_output, dtype, input_grads):
    # Two input blocks (as the critic's observations and actions), each with or without a gradient
    th.manual_seed(0)
    layers = nn.Sequential(*create_mlp(13, 5, [64, 32], nn.ReLU, squash_output=squash_output))
    blocks = [th.randn(256, 9, requires_grad=0 in input_grads), th.randn(256, 4, requires_grad=1 in input_grads)]
    amp = dtype == th.bfloat16
    results = []
    for use_fused in (False, True):
        layers.zero_grad(set_to_none=True)
        for block in blocks:
            block.grad = None
        fused_set = frozenset({dtype}) if use_fused else frozenset()
        with autocast(blocks[0].device, amp):
            output = mlp_forward(layers, *blocks, fused=fused_set)
            with th.no_grad():
                no_grad_output = mlp_forward(layers, *blocks, fused=fused_set)
        output.float().square().sum().backward()
        gradients = [p.grad for p in layers.parameters()] + [blocks[i].grad for i in input_grads]
        assert all(g is not None and g.dtype == th.float32 for g in gradients)
        assert all(block.grad is None for i, block in enumerate(blocks) if i not in input_grads)
        results.append([output.float(), no_grad_output.float(), *gradients])
    for reference, fused_result in zip(*results):
        if amp:  # The same oneDNN kernels, up to bf16 rounding of the fused bias
            th.testing.assert_close(fused_result, reference, rtol=2e-2, atol=2e-2 * reference.abs().max().item())
        else:
            th.testing.assert_close(fused_result, reference, rtol=1e-5, atol=1e-5)


@needs_kernel
def test_the_plain_layers_run_outside_the_fused_dtypes(monkeypatch):
    calls = []
    monkeypatch.setattr(fused, "_linear_relu", lambda *args: calls.append(args) or fused.F.relu(fused.F.linear(*args)))
    layers = nn.Sequential(*create_mlp(3, 2, [8], nn.ReLU))
    x = th.randn(4, 3)
    mlp_forward(layers, x, fused=frozenset({th.bfloat16}))  # float32 input outside autocast
    mlp_forward(layers.double(), x.double(), fused=frozenset({th.float32}))
    assert not calls
    layers.float()
    mlp_forward(layers, x, fused=frozenset({th.float32}))
    assert len(calls) == 1


@needs_kernel
@pytest.mark.parametrize("dtype", [th.float32, BFLOAT16])
def test_fused_kernel_operators(dtype):
    # Schema, fake (meta) implementation and aliasing of the operators compiled code calls
    assert kernel_works(dtype)  # registers them
    forward, backward = fused._OPERATORS["forward"], fused._OPERATORS["backward"]
    x, weight, bias = th.randn(8, 5, dtype=dtype), th.randn(4, 5, dtype=dtype), th.randn(4, dtype=dtype)
    th.library.opcheck(forward, (x, weight, bias))
    output = forward(x, weight, bias)
    for input_columns in ((0, 0), (0, 5), (2, 5)):
        for weight_grad in (False, True):
            th.library.opcheck(backward, (th.randn_like(output), x, weight, output, *input_columns, weight_grad))


@needs_kernel
def test_one_switch_chooses_the_fused_dtypes():
    assert fused_dtypes(False) == frozenset()
    assert fused_dtypes(None) == frozenset({th.bfloat16} if kernel_works(th.bfloat16) else ())
    assert fused_dtypes(True) == fused_dtypes(None) | {th.float32}
    env = make_vec_env("Pendulum-v1", n_envs=2)
    for option in (None, True, False):
        model = FastTD3("MlpPolicy", env, batch_size=64, policy_kwargs=dict(net_arch=[16], fuse_linear_relu=option))
        assert model.actor.fused == model.critic.fused == model.critic_target.fused == fused_dtypes(option)
        assert model.policy._get_constructor_parameters()["fuse_linear_relu"] is option


@pytest.mark.parametrize("fault", ["wrong", "missing"])
def test_a_missing_or_wrong_kernel_falls_back_to_the_plain_layers(monkeypatch, fault):
    def wrong(x, weight, bias):
        return th.relu(x @ weight.t())  # forgets the bias

    def missing(x, weight, bias):
        raise AttributeError("'_OpNamespace' 'mkldnn' object has no attribute '_linear_pointwise'")

    monkeypatch.setattr(fused, "_linear_relu", wrong if fault == "wrong" else missing)
    kernel_works.cache_clear()
    try:
        assert fused_dtypes(None) == fused_dtypes(True) == frozenset()
        model = FastTD3(
            "MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2), batch_size=64, learning_starts=0, amp=True, seed=0,
            policy_kwargs=dict(net_arch=[16], fuse_linear_relu=True),
        )  # fmt: skip
        assert model.actor.fused == frozenset()
        model.learn(40)  # trains on the plain layers, silently
        obs = th.randn(5, 3)
        with autocast(obs.device, True):
            assert th.equal(model.actor(obs), model.actor.mu(obs))
    finally:
        monkeypatch.undo()
        kernel_works.cache_clear()
