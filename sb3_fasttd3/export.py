"""Deployable policies: a model's deterministic actor, with its observation preprocessing and normaliser and the
rescaling of its actions to the env's bounds, exported to TorchScript or ONNX.

    from sb3_fasttd3.export import export_onnx, export_torchscript
    export_torchscript(model, "policy.pt")    # torch.jit.load("policy.pt")(obs) -> actions
    export_onnx(model, "policy.onnx")         # pip install "sb3-fasttd3[export]"; onnxruntime runs it

The exported function takes the actor's observations, batch first (for Dict observations, one input per
actor key, in ``exported_inputs(model)`` order: the critic-only keys are not inputs), in float32, and
returns the actions of ``model.predict(obs, deterministic=True)`` in the action space's shape. The batch
dimension is dynamic. ``examples/run_exported_policy.py`` runs both files without this package.
"""

import copy
import pathlib
from typing import Any

import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from torch import nn

from sb3_fasttd3.common.policies import FastPolicy


def exported_inputs(model: BaseAlgorithm) -> list[str]:
    """:return: The names of the exported policy's inputs: the actor keys of a Dict space, else ``["observation"]``."""
    keys = model.policy.actor_keys  # type: ignore[attr-defined]
    return ["observation"] if keys is None else list(keys)


class DeployedPolicy(nn.Module):
    """
    The deterministic actor of a model as one module of plain torch operations: preprocessing and
    normalisation of the actor's observations, features, network (the fused CPU kernels off), and the
    rescaling of the ``[-1, 1]`` actions to the action space's bounds and shape.

    :param model: A FastTD3 or FastSAC model
    """

    def __init__(self, model: BaseAlgorithm):
        super().__init__()
        policy = model.policy
        assert isinstance(policy, FastPolicy), f"Expected a policy of sb3-fasttd3, got {type(policy).__name__}"
        self.actor = copy.deepcopy(policy.actor).cpu().eval()
        for module in self.actor.modules():
            if hasattr(module, "fused"):
                module.fused = frozenset()  # plain layers: the fused kernel is a private oneDNN operator
        self.keys = policy.actor_keys
        self.action_shape = tuple(policy.action_space.shape)  # type: ignore[union-attr]
        self.register_buffer("low", policy.action_low.detach().cpu().clone())
        self.register_buffer("high", policy.action_high.detach().cpu().clone())

    def forward(self, *observations: th.Tensor) -> th.Tensor:
        obs: Any = observations[0] if self.keys is None else dict(zip(self.keys, observations))
        scaled = self.actor._predict(obs, deterministic=True)
        actions = self.low + 0.5 * (scaled + 1.0) * (self.high - self.low)
        return actions.reshape(-1, *self.action_shape)


def _example_inputs(model: BaseAlgorithm, batch: int = 2) -> tuple[th.Tensor, ...]:
    space = model.observation_space
    spaces_ = [space] if model.policy.actor_keys is None else [space[key] for key in model.policy.actor_keys]  # type: ignore[index]
    return tuple(th.as_tensor(th.stack([th.as_tensor(s.sample()) for _ in range(batch)]), dtype=th.float32) for s in spaces_)


def export_torchscript(model: BaseAlgorithm, path: str | pathlib.Path) -> pathlib.Path:
    """
    Write the model's deterministic policy as a TorchScript file (``torch.jit.load(path)(*observations)``).

    :return: The path written
    """
    module = DeployedPolicy(model)
    with th.no_grad():
        traced = th.jit.trace(module, _example_inputs(model), check_trace=False)
    path = pathlib.Path(path)
    th.jit.save(traced, str(path))
    return path


def export_onnx(model: BaseAlgorithm, path: str | pathlib.Path) -> pathlib.Path:
    """
    Write the model's deterministic policy as an ONNX file (inputs named as :func:`exported_inputs`, output
    ``action``, dynamic batch), with torch's ``torch.export``-based exporter.

    :raises ImportError: Without the ``[export]`` extra (onnx, onnxscript, onnxruntime)
    :return: The path written
    """
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as error:
        raise ImportError("ONNX export needs the export extra: pip install 'sb3-fasttd3[export]'") from error
    module = DeployedPolicy(model)
    inputs = _example_inputs(model)
    batch = th.export.Dim("batch")
    with th.no_grad():
        program = th.onnx.export(
            module,
            inputs,
            input_names=exported_inputs(model),
            output_names=["action"],
            # (forward's *observations are one argument to torch.export: a tuple of tensors)
            dynamic_shapes=(tuple({0: batch} for _ in inputs),),
            dynamo=True,
            verbose=False,
        )
    path = pathlib.Path(path)
    program.save(str(path))
    return path
