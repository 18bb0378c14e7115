"""Run an exported policy on a robot or in a simulator, without sb3-fasttd3, SB3 or gymnasium installed.

    python examples/run_exported_policy.py policy.pt   --obs-dim 17     # needs only torch
    python examples/run_exported_policy.py policy.onnx --obs-dim 17     # needs only onnxruntime (and numpy)

Write the files on the training machine with::

    from sb3_fasttd3.export import export_onnx, export_torchscript
    export_torchscript(model, "policy.pt")
    export_onnx(model, "policy.onnx")

The exported function contains the observation normaliser and the rescaling of actions to the
env's bounds: give it raw float32 observations (batch first; for Dict observations, one array per
actor key, in the order ``sb3_fasttd3.export.exported_inputs(model)`` lists) and send the actions it
returns to the actuators as they are. This script feeds random observations in place of sensor
readings and prints the actions and the time per call.
"""

import argparse
import time

import numpy as np


class TorchScriptPolicy:
    """A ``.pt`` file written by ``export_torchscript``: needs only torch."""

    def __init__(self, path: str):
        import torch

        torch.set_num_threads(1)  # one observation at a time: threads cost more than they give
        self.torch = torch
        self.module = torch.jit.load(path)

    def __call__(self, *observations: np.ndarray) -> np.ndarray:
        with self.torch.no_grad():
            return self.module(*(self.torch.from_numpy(obs) for obs in observations)).numpy()


class OnnxPolicy:
    """A ``.onnx`` file written by ``export_onnx``: needs only onnxruntime."""

    def __init__(self, path: str):
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(path, options, providers=["CPUExecutionProvider"])
        self.input_names = [node.name for node in self.session.get_inputs()]

    def __call__(self, *observations: np.ndarray) -> np.ndarray:
        return self.session.run(None, dict(zip(self.input_names, observations)))[0]


def load_policy(path: str) -> TorchScriptPolicy | OnnxPolicy:
    """:return: The policy in ``path``, chosen by its suffix (``.onnx``: ONNX, otherwise TorchScript)"""
    return OnnxPolicy(path) if path.endswith(".onnx") else TorchScriptPolicy(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("path", help="a .pt (TorchScript) or .onnx file")
    parser.add_argument(
        "--obs-dim", type=int, nargs="+", required=True, help="size of each input (one per actor key for Dict observations)"
    )
    parser.add_argument("--batch", type=int, default=1, help="observations per call (the batch dimension is dynamic)")
    parser.add_argument("--calls", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    policy = load_policy(args.path)
    rng = np.random.default_rng(args.seed)
    observations = [rng.normal(size=(args.batch, dim)).astype(np.float32) for dim in args.obs_dim]
    actions = policy(*observations)  # the first call of a TorchScript module optimises it
    start = time.perf_counter()
    for _ in range(args.calls):
        actions = policy(*observations)
    per_call = (time.perf_counter() - start) / args.calls
    np.set_printoptions(precision=4, suppress=True)
    print(f"actions, shape {actions.shape}:\n{actions}")
    print(f"{per_call * 1e6:.0f} us per call (batch {args.batch}, {type(policy).__name__})")


if __name__ == "__main__":
    main()
