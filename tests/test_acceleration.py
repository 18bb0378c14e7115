"""bf16 autocast, torch.compile with its eager fallback, and the absence of host syncs in train()."""

import warnings

import pytest
import torch as th

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common import acceleration, fused
from sb3_fasttd3.common.acceleration import CompiledFunction, cpu_has_bf16_matmul, resolve_amp
from tests.helpers import ACCELERATION, small_model


def trained_model(**kwargs) -> FastTD3:
    """:return: A FastTD3 model (ACCELERATION's arguments, overridden by ``kwargs``) trained for 200 transitions."""
    return small_model(config=ACCELERATION, **kwargs).learn(200)


def test_amp_resolution():
    cpu = th.device("cpu")
    assert resolve_amp("auto", cpu) == cpu_has_bf16_matmul()
    assert resolve_amp(True, cpu) and not resolve_amp(False, cpu)
    with pytest.raises(ValueError, match="amp must be one of True, False, 'auto' \\(got 'fp16'\\)"):
        FastTD3("MlpPolicy", "NoSuchEnv-v0", amp="fp16")
    with pytest.raises(ValueError, match="compile must be one of True, False, 'default', 'reduce-overhead'"):
        FastTD3("MlpPolicy", "NoSuchEnv-v0", compile="fastest")


def test_bf16_and_fp32_losses_agree():
    model = trained_model(amp=False)
    data = model.replay_buffer.sample(model.batch_size)
    results = {}
    for use_amp in (False, True):
        model._use_amp = use_amp
        model.critic.zero_grad(set_to_none=True)
        th.manual_seed(1)  # same target smoothing noise
        critic_loss, stats = model._critic_loss(data)
        q_mean = stats["q_mean"]
        critic_loss.backward()
        actor_loss, _ = model._actor_loss(data)
        gradient = th.cat([p.grad.flatten() for p in model.critic.parameters()])
        results[use_amp] = (critic_loss.item(), q_mean.item(), actor_loss.item(), gradient)
        assert critic_loss.dtype == th.float32 and actor_loss.dtype == th.float32
    (loss32, q32, actor32, grad32), (loss16, q16, actor16, grad16) = results[False], results[True]
    assert loss16 == pytest.approx(loss32, rel=2e-2)
    assert q16 == pytest.approx(q32, rel=2e-2, abs=0.5)
    assert actor16 == pytest.approx(actor32, rel=2e-2, abs=0.5)
    assert th.nn.functional.cosine_similarity(grad16, grad32, dim=0) > 0.98


def test_train_makes_no_host_sync(monkeypatch):
    # (gradient clipping on: its norm and scaling stay on the device too)
    model = trained_model(amp=True, max_grad_norm=1.0)
    model._monitor.statistics.pop()

    def forbidden(*args, **kwargs):
        raise AssertionError("host synchronisation in train()")

    for name in ("item", "tolist", "cpu", "numpy", "__bool__", "__int__", "__float__"):
        monkeypatch.setattr(th.Tensor, name, forbidden)
    model.train(gradient_steps=4, batch_size=model.batch_size)
    monkeypatch.undo()
    assert model._n_updates > 4
    # ...diagnostics included (read at the log dump)
    recorded = model._monitor.statistics.means()
    for name in ("critic_grad_norm", "actor_grad_norm", "actor_tanh_saturation", "q_mean", "target_mass_below_support"):
        assert name in recorded


def test_compile_failure_falls_back_to_eager_with_one_warning_per_function(monkeypatch):
    def broken_compile(function, **kwargs):
        def fail(*args):
            raise RuntimeError("backend exploded")

        return fail

    monkeypatch.setattr(acceleration.th, "compile", broken_compile)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = trained_model(compile=True)
        model.learn(100)
    messages = sorted(str(w.message) for w in caught if "failed (RuntimeError: backend exploded)" in str(w.message))
    # The functions that ran: each warns once, then runs eagerly (the deterministic policy is for action_noise)
    names = ["the actor loss", "the critic loss", "the rollout policy"]
    assert [message.split(" failed")[0] for message in messages] == [f"torch.compile of {name}" for name in names]
    assert not model._critic_loss_fn.is_compiled and not model._exploration_fn.is_compiled
    assert model._n_updates == 2 * 150


def test_a_slow_compilation_is_reported(monkeypatch):
    slow_function_called = []

    def slow_compile(function, **kwargs):
        def slow(*args):
            import time

            time.sleep(0.3)
            slow_function_called.append(True)
            return function(*args)

        return slow

    monkeypatch.setattr(acceleration.th, "compile", slow_compile)
    compiled = CompiledFunction(lambda x: x + 1, "default", "a test function", slow_compile_warning_s=0.05)
    with pytest.warns(UserWarning, match="torch.compile of a test function is still running after"):
        assert compiled(1) == 2
    assert slow_function_called and compiled.first_call_seconds >= 0.3


@pytest.mark.slow
@pytest.mark.parametrize("amp", [False, True])
def test_compiled_training_matches_eager_losses(amp):
    """Real inductor compilation on this CPU (C++ compiler needed): same losses as eager on the same batch."""
    model = trained_model(compile=True, amp=amp)
    assert model._critic_loss_fn.is_compiled and model._critic_loss_fn.first_call_seconds is not None
    data = model.replay_buffer.sample(model.batch_size)
    th.manual_seed(3)
    compiled_loss, _ = model._critic_loss_fn(data)
    th.manual_seed(3)
    eager_loss, _ = model._critic_loss(data)
    # The target noise RNG differs between inductor and eager; target_policy_noise is tiny (0.001)
    assert compiled_loss.item() == pytest.approx(eager_loss.item(), rel=1e-3 if not amp else 2e-2)
    tolerance = dict(rel=1e-4, abs=1e-4) if not amp else dict(rel=2e-2, abs=1e-2)
    assert model._actor_loss_fn(data)[0].item() == pytest.approx(model._actor_loss(data)[0].item(), **tolerance)
    if amp and fused.kernel_works(th.bfloat16):
        # On CPU the compiled bf16 steps call the fused kernels' operators, forward and backward
        with th.profiler.profile(activities=[th.profiler.ProfilerActivity.CPU]) as profile:
            model.train(gradient_steps=2, batch_size=model.batch_size)
        events = {event.key for event in profile.key_averages()}
        assert {"sb3_fasttd3::linear_relu", "sb3_fasttd3::linear_relu_backward"} <= events


@pytest.mark.slow
def test_every_model_compiles_its_own_graphs(monkeypatch):
    # Dynamo keeps compiled code and its recompile budget per code object, and runs a function eagerly,
    # silently, once the budget is spent: models of different shapes in one process (e.g. -optimize trials)
    # would spend it for each other. Each model compiles its own copy of the functions instead.
    graphs = []

    def counting_backend(graph_module, example_inputs):
        graphs.append(graph_module)
        return graph_module.forward

    real_compile = th.compile
    monkeypatch.setattr(
        acceleration.th, "compile", lambda function, mode=None: real_compile(function, backend=counting_backend)
    )
    for i in range(th._dynamo.config.recompile_limit + 2):
        before = len(graphs)
        model = trained_model(compile=True, batch_size=64 + 8 * i)
        assert model._critic_loss_fn.is_compiled
        assert len(graphs) > before, f"model {i} ran its functions without compiling them"
