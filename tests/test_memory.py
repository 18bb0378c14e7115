"""
Training keeps no memory it does not need: no autograd graph outlives a gradient step, and the host memory
in use does not grow with the number of updates (the soak's steady RSS rise, benchmarks/soak.py).
"""

import pytest
import torch as th

from sb3_fasttd3.common.utils import malloc_in_use
from tests.envs import pendulum
from tests.helpers import SMALL_PENDULUM, SMALL_SIMBA, both_algorithms, small_model

CONFIGS = {
    "explicit support": (None, SMALL_PENDULUM),
    "fitted support": (None, {**SMALL_PENDULUM, "v_min": "auto", "v_max": "auto"}),
    "SimbaV2": ("SimbaV2Policy", SMALL_SIMBA),
}


def malloc_in_use_or_skip() -> int:
    in_use = malloc_in_use()
    if in_use is None:
        pytest.skip("needs glibc's mallinfo2")
    return in_use


def tensors_holding_graphs(model) -> list[str]:
    """:return: The names of the model's tensors (weights, buffers, statistics) that hold an autograd graph."""
    named = dict(model.policy.state_dict(keep_vars=True))
    named.update({name: value for name, value in vars(model).items() if isinstance(value, th.Tensor)})
    named.update({f"statistics.{name}": value for name, value in model._monitor.statistics._sums.items()})
    return [name for name, tensor in named.items() if tensor.grad_fn is not None]


def trained_model(algorithm, config_name: str):
    policy, config = CONFIGS[config_name]
    model = small_model(pendulum(), algorithm, policy=policy, config=config)
    model.learn(200)
    return model


@both_algorithms
@pytest.mark.parametrize("config_name", list(CONFIGS))
def test_no_autograd_graph_outlives_a_gradient_step(algorithm, config_name):
    # The target critics' Polyak update once ran with autograd on: their weights held a graph that grew every update
    model = trained_model(algorithm, config_name)
    model.train(gradient_steps=5, batch_size=model.batch_size)
    assert tensors_holding_graphs(model) == []


@both_algorithms
def test_host_memory_in_use_does_not_grow_with_updates(algorithm):
    model = trained_model(algorithm, "explicit support")
    model.train(gradient_steps=50, batch_size=model.batch_size)  # allocator caches and lazily built state settle
    updates = 300
    before = malloc_in_use_or_skip()
    model.train(gradient_steps=updates, batch_size=model.batch_size)
    growth_per_update = (malloc_in_use_or_skip() - before) / updates
    # The leak this guards against held about 6.5 KB per update; a settled update holds nothing
    assert growth_per_update < 512, f"{growth_per_update:.0f} bytes more in use per gradient step"
