"""Pinned training results: seeded short runs give bit-identical parameters across refactors (fp32, eager, CPU).

The digests were recorded from commit 279e5f4 (before the algorithm was separated from its plumbing),
with its fused Linear+ReLU kernels off in float32 (``FUSE_LINEAR_RELU = False`` there), which is the
float32 default since. The runs happen in a subprocess whose CPU kernels are pinned (PORTABLE_KERNELS:
AVX2 code paths of ATen and oneDNN, MKL's conditional numerical reproducibility), so that the bits do
not depend on which x86 CPU runs them (an AVX-512 or an AMX machine would otherwise sum in another
order). A change of a digest means a change of behaviour: say so, and why, before recording new figures.

    python -m tests.test_regression   # prints the digests (set PORTABLE_KERNELS in the environment first)
"""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.envs import BatchedPendulumEnv
from tests.test_asymmetric import noisy_pendulum
from tests.test_fasttd3 import counter_env

FP32 = dict(batch_size=64, num_atoms=11, v_min=-100.0, v_max=100.0, amp=False, compile=False)
SMALL_NETS = dict(net_arch=[32, 32])
# (SimbaV2's AdamW weight decay of 3c52a3e, where the digests were recorded: the default is now 0)
SIMBA_NETS = dict(net_arch=dict(pi=[32], qf=[32, 32]), optimizer_kwargs=dict(weight_decay=0.1))


def trained(name: str) -> FastTD3 | FastSAC:
    if name == "pendulum-nstep-reward-scaling":
        env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
        model = FastTD3("MlpPolicy", env, seed=0, n_steps=3, normalize_reward=True, learning_starts=20, **FP32,
                        policy_kwargs=SMALL_NETS)  # fmt: skip
        return model.learn(300)
    if name == "asymmetric-dict":
        env = noisy_pendulum(n_envs=2, seed=0)
        return FastTD3("MultiInputPolicy", env, seed=1, learning_starts=32, **FP32, policy_kwargs=SMALL_NETS).learn(200)
    if name == "tensor-env-no-cdq":
        env = BatchedPendulumEnv(8, seed=0)
        model = FastTD3("MlpPolicy", env, seed=2, use_cdq=False, policy_delay=1, learning_starts=64, **FP32,
                        policy_kwargs=SMALL_NETS)  # fmt: skip
        return model.learn(400)
    if name == "fastsac-pendulum":
        env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
        return FastSAC("MlpPolicy", env, seed=4, n_steps=2, learning_starts=20, **FP32, policy_kwargs=SMALL_NETS).learn(200)
    if name == "simbav2-fasttd3":
        env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
        model = FastTD3("SimbaV2Policy", env, seed=5, learning_starts=20, **FP32,
                        policy_kwargs=SIMBA_NETS)  # fmt: skip
        return model.learn(200)
    if name == "simbav2-fastsac":
        env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
        model = FastSAC("SimbaV2Policy", env, seed=6, learning_starts=20, **FP32,
                        policy_kwargs=SIMBA_NETS)  # fmt: skip
        return model.learn(200)
    assert name == "terminations-nstep"
    env = counter_env(n_envs=2, max_steps=5, terminate_at=3)
    return FastTD3("MlpPolicy", env, seed=3, n_steps=2, learning_starts=8, **FP32, policy_kwargs=SMALL_NETS).learn(120)


#: Digests of the trained actor, critic and critic target parameters, per CPU vendor: the portable kernels give the
#: same bits on every Intel CPU seen (AMX, AVX-512), but MKL's compatible code path sums in another order on AMD's.
#: Intel's FastTD3 digests were recorded from 279e5f4; AMD's, and FastSAC's and SimbaV2's, from 3c52a3e (before the
#: base class was split into the loss, checkpoint and monitor pieces), whose FastTD3 code is 279e5f4's in effect.
#: A vendor's missing entries are recorded by running this module at 3c52a3e on one of its CPUs.
PINNED = {
    "GenuineIntel": {
        "pendulum-nstep-reward-scaling": "301c72e8a38d2fa1",
        "asymmetric-dict": "32d81880f4fae40e",
        "tensor-env-no-cdq": "c33993754e9a54d8",
        "terminations-nstep": "83d93c03bc7915a6",
    },
    "AuthenticAMD": {
        "pendulum-nstep-reward-scaling": "49aa5e8f490d24de",
        "asymmetric-dict": "0a388c3a575622a9",
        "tensor-env-no-cdq": "263bab77ee368797",
        "terminations-nstep": "23dd915b3545ef83",
        "fastsac-pendulum": "62a049d759b1caa3",
        "simbav2-fasttd3": "8e03a55c037938d9",
        "simbav2-fastsac": "95b508029b2cfe30",
    },
}
CASES = sorted({name for digests in PINNED.values() for name in digests})
#: CPU kernels that give the same bits on any x86 CPU with AVX2
PORTABLE_KERNELS = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_CBWR": "COMPATIBLE"}


def digest(model: FastTD3 | FastSAC) -> str:
    tensors = [*model.actor.parameters(), *model.critic.parameters(), *model.critic_target.parameters()]
    assert all(th.isfinite(tensor).all() for tensor in tensors)
    return hashlib.sha256(b"".join(tensor.detach().cpu().contiguous().numpy().tobytes() for tensor in tensors)).hexdigest()[
        :16
    ]


def cpu_vendor() -> str:
    """:return: The CPU's vendor string (``GenuineIntel``, ``AuthenticAMD``...), from /proc/cpuinfo."""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("vendor_id"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def test_seeded_training_gives_the_pinned_parameters():
    vendor = cpu_vendor()
    if vendor not in PINNED:
        pytest.skip(f"no digests recorded for {vendor} CPUs (run this module at 3c52a3e on one to record them)")
    repository = Path(__file__).resolve().parent.parent
    environment = {**os.environ, **PORTABLE_KERNELS, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(repository)}
    result = subprocess.run(
        [sys.executable, "-m", "tests.test_regression"], cwd=repository, env=environment, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr[-3000:]
    digests = json.loads(result.stdout.splitlines()[-1])
    assert {name: digests[name] for name in PINNED[vendor]} == PINNED[vendor]


if __name__ == "__main__":
    th.set_num_threads(1)
    print(json.dumps({name: digest(trained(name)) for name in CASES}))
